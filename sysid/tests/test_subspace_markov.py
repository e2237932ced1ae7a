"""The Markov route for ``B`` (eqs 17-19): ``markov_b`` against the least-squares problem it solves, and the
per-sample schedule of ``run_loop`` (an exact solve every ``markov_refresh(M)`` samples, ``B`` carried by
the basis change in between) against a solve at every sample (docs/subspace.md, "B routes")."""

from __future__ import annotations

import numpy as np
import pytest

import sysid.subspace as subspace
from sysid.subspace import closed_loop_subspace
from sysid.subspace import examples as ex
from sysid.subspace._kernel import initial_state, markov_refresh, run_loop
from sysid.subspace.realisation import markov_b
from sysid.subspace.trackers import TRACKERS


def _reference_b(W: np.ndarray, G: np.ndarray, m: int, r: int, M: int) -> np.ndarray:
    """``argmin_B sum_j |Pi_perp(W) (G_j - S_j B)|^2`` by stacking every projected block column (numpy)."""
    q, n = W.shape
    Pi = np.eye(q) - W @ np.linalg.pinv(W)
    S_rows, G_rows = [], []
    for j in range(M - 1):
        S = np.zeros((q, n))
        S[(j + 1) * m:] = W[:q - (j + 1) * m]  # W shifted down by j + 1 block rows
        S_rows.append(Pi @ S)
        G_rows.append(Pi @ G[:, j * r:(j + 1) * r])
    return np.linalg.lstsq(np.vstack(S_rows), np.vstack(G_rows), rcond=None)[0]


@pytest.mark.parametrize(("m", "r", "n", "M"), [(4, 2, 4, 10), (2, 2, 4, 30), (1, 1, 6, 20), (3, 2, 5, 7),
                                                (2, 1, 3, 4)])
def test_markov_b_solves_the_stacked_least_squares(m, r, n, M):
    rng = np.random.default_rng(m * 100 + M)
    W = rng.standard_normal((m * M, n))
    G = rng.standard_normal((m * M, r * M + 1))
    B = np.zeros((n, r))
    markov_b(W, G, m, r, M, B)
    ref = _reference_b(W, G, m, r, M)
    np.testing.assert_allclose(B, ref, rtol=0, atol=1e-11 * np.abs(ref).max())


def _run_to(r: np.ndarray, y: np.ndarray, M: int, stop: int, b_every: int) -> tuple:
    """The loop (API, order 4) over columns ``M - 1 .. stop - 1``: its state and outputs."""
    N, nr = r.shape
    m = y.shape[1]
    n = 4
    A, B, C, T = (np.zeros((N, n, n)), np.zeros((N, n, nr)), np.zeros((N, m, n)), np.zeros((N, n, n)))
    state = initial_state(nr, m, M, n, 1e-3)
    run_loop(np.ascontiguousarray(r).ravel(), np.ascontiguousarray(y).ravel(), M - 1, stop, nr, m, M, n,
             0.98, 0.98, TRACKERS["api"], False, 1, 0.9, 0.0, 0, 0.0, np.zeros(N, dtype=np.bool_), 1.0,
             state, A, B, C, T, b_every)
    return state, B


def test_markov_b_on_the_arm_is_the_stacked_least_squares():
    # the recursion's own G and basis W on the paper's arm (angles only: 2 outputs < order 4), SNR 30
    rec = ex.two_link_arm(0, snr=30, n_samples=3000)
    r, y = rec.r / rec.r.std(axis=0), rec.y[:, :2] / rec.y[:, :2].std(axis=0)
    M = 20
    for stop in (1500, 3000):
        state, B = _run_to(r, y, M, stop, 1)
        G, Wh = state[1], state[6]
        ref = _reference_b(Wh, G[:, :-1], 2, 2, M)
        np.testing.assert_allclose(B[stop - 1], ref, rtol=0, atol=1e-10 * np.abs(ref).max())


def _both(r: np.ndarray, y: np.ndarray, dt: float, monkeypatch: pytest.MonkeyPatch, **kw) -> tuple:
    """``closed_loop_subspace`` with ``B`` solved at every sample, and with the default schedule."""
    with monkeypatch.context() as mp:
        mp.setattr(subspace, "run_loop", lambda *a: run_loop(*a, 1))
        exact = closed_loop_subspace(r, y, dt=dt, **kw)
    return exact, closed_loop_subspace(r, y, dt=dt, **kw)


def _markov_parameters(res, s: int) -> np.ndarray:
    """``C A^i B``, ``i = 0 .. 3``, per sample from ``s`` on (basis-free)."""
    out, X = [], res.B[s:]
    for _ in range(4):
        out.append(res.C[s:] @ X)
        X = res.A[s:] @ X
    return np.stack(out, axis=1)


def test_schedule_solves_every_few_samples_and_carries_b_between(monkeypatch):
    rec = ex.two_link_arm(0, snr=30, n_samples=3000)
    M = 20
    exact, sched = _both(rec.r, rec.y[:, :2], rec.dt, monkeypatch, order=4, hankel_rows=M)
    assert sched.params["b_route"] == "markov" and markov_refresh(M) == 5
    k = np.arange(M - 1, len(rec.r))
    solved = k[(k - (M - 1)) % 5 == 0]
    carried = k[(k - (M - 1)) % 5 != 0]
    # A, C, the basis changes do not depend on B; at the solved samples B is the same solve
    np.testing.assert_array_equal(sched.A, exact.A)
    np.testing.assert_array_equal(sched.basis_change, exact.basis_change)
    np.testing.assert_array_equal(sched.B[solved], exact.B[solved])
    carry = np.einsum("tij,tjk->tik", sched.basis_change[carried], sched.B[carried - 1])
    np.testing.assert_allclose(sched.B[carried], carry, rtol=0, atol=1e-12 * np.abs(sched.B).max())
    assert not np.array_equal(sched.B[carried], exact.B[carried])


def test_schedule_does_not_depend_on_the_chunks(monkeypatch):
    rec = ex.two_link_arm(1, snr=50, n_samples=2000)
    kw = {"dt": rec.dt, "order": 4, "hankel_rows": 9}  # refresh every 3 samples; chunks of 7 columns
    whole = closed_loop_subspace(rec.r, rec.y[:, :2], **kw)
    monkeypatch.setattr(subspace, "PROGRESS_CHUNK", 7)
    chunked = closed_loop_subspace(rec.r, rec.y[:, :2], progress=lambda f: None, **kw)
    np.testing.assert_array_equal(chunked.B, whole.B)
    np.testing.assert_array_equal(chunked.simulated_output, whole.simulated_output)


def _check_as_accurate(exact, sched, M: int, fit_points: float) -> None:
    """The same validation fit, and Markov parameters closer to the per-sample solve than that solve
    moves in one refresh interval (the carried B is on average half an interval old)."""
    assert np.all(np.abs(sched.fit_percent - exact.fit_percent) <= fit_points), (exact.fit_percent,
                                                                               sched.fit_percent)
    s = exact.settled_index
    h_exact, h_sched = _markov_parameters(exact, s), _markov_parameters(sched, s)
    R = markov_refresh(M)
    diff = np.linalg.norm(h_sched - h_exact) / np.linalg.norm(h_exact)
    moves = np.linalg.norm(h_exact[R:] - h_exact[:-R]) / np.linalg.norm(h_exact)
    assert diff <= 0.7 * moves, (diff, moves)


def test_schedule_is_as_accurate_on_the_arm(monkeypatch):
    # measured: fits 84.16 / 84.04 % (every sample) and 84.15 / 84.04 % (schedule); Markov parameters
    # 1.3 % apart, where the per-sample solve moves 2.6 % in 5 samples
    rec = ex.two_link_arm(0, snr=30)
    exact, sched = _both(rec.r, rec.y[:, :2], rec.dt, monkeypatch, order=4, hankel_rows=20)
    _check_as_accurate(exact, sched, 20, 0.5)


def test_schedule_keeps_the_lti_markov_parameters():
    # noise-free LTI closed loop, 2 outputs of 4 states: the carried B gives the true Markov parameters
    rng = np.random.default_rng(0)
    n, N = 4, 3000
    A = np.array([[0.9, 0.3, 0, 0], [-0.3, 0.9, 0, 0], [0, 0, 0.6, 0.5], [0, 0, -0.5, 0.6]])
    B = rng.standard_normal((n, 2))
    C = rng.standard_normal((2, n))
    r = rng.standard_normal((N, 2))
    x = np.zeros(n)
    y = np.empty((N, 2))
    for k in range(N):
        y[k] = C @ x
        x = A @ x + B @ r[k]
    res = closed_loop_subspace(r, y, dt=0.01, order=4, hankel_rows=12)
    k = [t for t in range(N - 8, N) if (t - 11) % markov_refresh(12) != 0]  # carried samples
    for t in k:
        for i in range(4):
            h_true = C @ np.linalg.matrix_power(A, i) @ B
            h_est = res.C[t] @ np.linalg.matrix_power(res.A[t], i) @ res.B[t]
            np.testing.assert_allclose(h_est, h_true, rtol=0, atol=1e-6 * np.abs(h_true).max())
    assert np.all(res.fit_percent > 99.9)


def test_schedule_is_as_accurate_on_the_spring_mass(monkeypatch):
    # SNR 50, M = 60 (refresh every 15 samples): fits 49.85 / 50.98 % against 50.17 / 51.29 %
    rec = ex.spring_mass(0, snr=50)
    exact, sched = _both(rec.r, rec.y, rec.dt, monkeypatch, order=4, hankel_rows=60, forgetting=0.998)
    _check_as_accurate(exact, sched, 60, 1.0)
