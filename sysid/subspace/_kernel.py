"""The per-sample loop (numba): projection (1.1) -> tracker (1.2) -> realisation (2.1, 2.2), and the
validation simulation (section 3). Everything here works on unit-variance data; a constant regressor
appended to each input Hankel column (and to the direct-route regressor) absorbs offsets."""

from __future__ import annotations

import numpy as np
from numba import njit

from sysid.subspace.preprocess import projection_step
from sysid.subspace.realisation import _dot, markov_b, shift_a, solve_small
from sysid.subspace.trackers import TREND, tracker_step, trend_step

_FM = {"reassoc", "contract", "arcp"}  # SIMD reductions; no nnan/ninf assumptions


@njit(cache=True, fastmath=_FM)
def forget_past(P: np.ndarray, Z: np.ndarray, Phi: np.ndarray, Cz: np.ndarray, Pb: np.ndarray,
                discount: float, trend: bool) -> None:
    """Scale the information of the past by ``discount`` in every recursion, in place: the inverse
    covariances (projection ``P = R_uu^-1``, the tracker's ``Z``, the direct-B ``Pb``) by ``1 / discount``,
    the trend tracker's information ``Phi`` and cross-term ``Cz`` by ``discount``. The estimates
    themselves (``G``, ``W``, ``Th``, the trend fit) are ratios of these and do not change; the next
    samples then outweigh the past, as after a restart that keeps the current basis as its prior."""
    inv = 1.0 / discount
    P *= inv
    Pb *= inv
    if trend:
        Phi *= discount
        Cz *= discount
    else:
        Z *= inv


def initial_state(r: int, m: int, M: int, n: int, prior: float) -> tuple[np.ndarray, ...]:
    """The recursions' state before the first column, as :func:`run_loop` carries it from chunk to chunk:
    ``(P, G, W, Z, Cz, Phi, Wh, Pb, Th, detector)``. ``P = I / prior`` (``R_uu^-1`` with a prior worth
    ``prior`` samples), ``W = [I; 0]`` (table 1), the trend tracker's ``W0 = W, W1 = 0`` with information
    1e-3 (``trackers.trend_init``), the direct-B RLS ``Pb = I / prior``; ``detector`` holds the jump
    detector's short and long energies and its hold counter."""
    p = r * M + 1  # + a constant regressor: offsets in r and y are projected out exactly
    q = m * M
    W = np.eye(q, n)
    Cz = np.zeros((q, 2 * n))
    Cz[:n, :n] = 1e-3 * np.eye(n)
    d = m + r + 1
    return (np.eye(p) / prior, np.zeros((q, p)), W, np.eye(n), Cz, 1e-3 * np.eye(2 * n), W.copy(),
            np.eye(d) / prior, np.zeros((m, d)), np.zeros(3))


@njit(cache=True)
def markov_refresh(M: int) -> int:
    """Samples between two exact solves of the Markov-route ``B`` in :func:`run_loop`: ``ceil(M / 4)``.

    ``markov_b`` is ``O(M^2)`` a call; shared by ``ceil(M / 4)`` samples it costs ``O(M)`` a sample.
    Measured (docs/subspace.md, "B routes"): validation fits within 1.1 points of a solve every sample
    (mostly within 0.2), and the Markov parameters of the carried ``B`` about half as far from that solve
    as the solve itself moves in one interval.
    """
    return max(1, -(-M // 4))


@njit(cache=True, fastmath=_FM)
def run_loop(rflat: np.ndarray, yflat: np.ndarray, start: int, stop: int, r: int, m: int, M: int, n: int,
             beta: float, lam: float, code: int, direct_b: bool, shift: int,
             beta_fast: float, kappa: float, settle: int, horizon: float, cuts: np.ndarray,
             discount: float, state: tuple, A_out: np.ndarray, B_out: np.ndarray, C_out: np.ndarray,
             T_out: np.ndarray, b_every: int = 0) -> None:
    """Fill ``A_out[t], B_out[t], C_out[t]`` (basis of ``W(t)``) and ``T_out[t] = pinv(W(t)) W(t-1)``
    for ``t = start .. stop-1`` (``start >= M-1``) from the Hankel column that ends at sample ``t``,
    updating ``state`` (:func:`initial_state`) in place, so consecutive calls continue one run. With the
    trend tracker the realisation uses its basis extrapolated ``horizon`` samples ahead
    (``trackers.trend_step``). Where ``cuts[t]`` is set, every recursion's accumulated information is
    multiplied by ``discount`` before column ``t`` (a known change point: the past then weighs like
    ``discount`` of itself).

    Markov route (``direct_b`` false): ``B(t)`` is solved by ``markov_b`` at the columns
    ``t = M - 1 + i * b_every`` (``b_every = 0``: :func:`markov_refresh`, ``1``: every column) and
    carried into the new basis in between, ``B(t) = T(t) B(t - 1)`` (held in state-space terms, as the
    validation simulation carries the state); the schedule depends on ``t`` only, so chunks do not
    change it."""
    P, G, W, Z, Cz, Phi, Wh, Pb, Th, detector = state
    p = r * M + 1
    q = m * M
    Wprev = Wh.copy()
    w = np.empty(p)
    z = np.empty(q)
    ubar = np.empty(p)
    ubar[p - 1] = 1.0
    # direct route for B (outputs >= order): RLS of y(t) on phi = [y(t-1); r(t-1)], eq 15
    d = m + r + 1
    phi = np.empty(d)
    hb = np.empty(d)
    ctp = np.empty((n, r))
    gram = np.empty((n, n))
    cross = np.empty((n, n))
    Wht = np.empty((n, q))
    Wpt = np.empty((n, q))
    # change detection (optional, kappa > 0): the energy of z outside the tracked subspace, short average
    # against a long baseline; a jump in the dynamics makes it leap, and both recursions then forget
    # with beta_fast for a few of their memories
    e_fast = detector[0]
    e_base = detector[1]
    hold = int(detector[2])
    hold_len = int(3.0 / (1.0 - beta_fast)) if beta_fast < 1.0 else 0
    every = b_every if b_every > 0 else markov_refresh(M)
    for t in range(start, stop):
        ubar[:p - 1] = rflat[(t - M + 1) * r:(t + 1) * r]
        ybar = yflat[(t - M + 1) * m:(t + 1) * m]
        if cuts[t]:
            forget_past(P, Z, Phi, Cz, Pb, discount, code == TREND)
        b_t = beta
        l_t = lam
        if hold > 0:
            b_t = beta_fast
            l_t = min(lam, beta_fast)
            hold -= 1
        projection_step(P, G, ubar, ybar, l_t, w, z)
        if kappa > 0.0:
            zz = 0.0
            for i in range(q):
                zz += z[i] * z[i]
            ss = 0.0
            for j in range(n):
                acc = 0.0
                for i in range(q):
                    acc += W[i, j] * z[i]
                ss += acc * acc
            out = max(zz - ss, 0.0)
            e_fast = 0.8 * e_fast + 0.2 * out
            if hold == 0:
                e_base = beta * e_base + (1.0 - beta) * out
            if t > settle and hold == 0 and e_fast > kappa * e_base:
                hold = hold_len
        Wprev[:, :] = Wh
        if code == TREND:
            trend_step(W, Cz, Phi, z, b_t, Wh, horizon)
        else:
            tracker_step(code, W, Z, z, b_t)
            Wh[:, :] = W
        shift_a(Wh, m, A_out[t], shift)
        for i in range(m):
            for j in range(n):
                C_out[t, i, j] = Wh[i, j]
        # basis change from W(t-1) to W(t): dot products over the rows of the transposed bases
        for i in range(q):
            for a in range(n):
                Wht[a, i] = Wh[i, a]
                Wpt[a, i] = Wprev[i, a]
        for a in range(n):
            x = Wht[a]
            for b in range(n):
                cross[a, b] = _dot(x, Wpt[b])
                if b >= a:
                    g = _dot(x, Wht[b])
                    gram[a, b] = g
                    gram[b, a] = g
        solve_small(gram, cross, T_out[t])
        if direct_b:
            for i in range(m):
                phi[i] = yflat[(t - 1) * m + i]
            for i in range(r):
                phi[m + i] = rflat[(t - 1) * r + i]
            phi[d - 1] = 1.0
            for i in range(d):
                acc = 0.0
                for j in range(d):
                    acc += Pb[i, j] * phi[j]
                hb[i] = acc
            den = lam
            for i in range(d):
                den += phi[i] * hb[i]
            for i in range(m):
                err = yflat[t * m + i]
                for j in range(d):
                    err -= Th[i, j] * phi[j]
                for j in range(d):
                    Th[i, j] += err * hb[j] / den
            for i in range(d):
                for j in range(i, d):
                    v = (Pb[i, j] - hb[i] * hb[j] / den) / lam
                    Pb[i, j] = v
                    Pb[j, i] = v
            # B = C^+ Psi, Psi = Th[:, m:m+r]  (normal equations with C = the first m rows of Wh)
            for a in range(n):
                for b in range(n):
                    acc = 0.0
                    for i in range(m):
                        acc += Wh[i, a] * Wh[i, b]
                    gram[a, b] = acc
                for c in range(r):
                    acc = 0.0
                    for i in range(m):
                        acc += Wh[i, a] * Th[i, m + c]
                    ctp[a, c] = acc
            solve_small(gram, ctp, B_out[t])
        elif (t - (M - 1)) % every == 0:
            markov_b(Wh, G, m, r, M, B_out[t])
        else:  # B(t) = T(t) B(t-1): the last solve, carried into the basis of W(t)
            Tt = T_out[t]
            Bp = B_out[t - 1]
            for a in range(n):
                for c in range(r):
                    acc = 0.0
                    for e in range(n):
                        acc += Tt[a, e] * Bp[e, c]
                    B_out[t, a, c] = acc
    detector[0] = e_fast
    detector[1] = e_base
    detector[2] = hold


@njit(cache=True, fastmath=_FM)
def simulate(A: np.ndarray, B: np.ndarray, C: np.ndarray, T: np.ndarray, rs: np.ndarray, x0: np.ndarray,
             start: int, stop: int, use_input: bool) -> np.ndarray:
    """Simulate the identified realisation from ``x(start) = x0`` up to ``stop`` (exclusive):
    ``x(t+1) = T(t+1) (A(t) x(t) + B(t) r(t))`` (state carried into the basis of ``W(t+1)``),
    ``y(t) = C(t) x(t)``. Rows outside ``[start, stop)`` are zero. Plain loops: the products are a few
    elements long, far below what a library call pays for itself."""
    N = rs.shape[0]
    m = C.shape[1]
    n = A.shape[1]
    nr = B.shape[2]
    out = np.zeros((N, m))
    x = x0.copy()
    xn = np.empty(n)
    for t in range(start, stop):
        Ct = C[t]
        At = A[t]
        for i in range(m):
            acc = 0.0
            for j in range(n):
                acc += Ct[i, j] * x[j]
            out[t, i] = acc
        for i in range(n):
            acc = 0.0
            for j in range(n):
                acc += At[i, j] * x[j]
            if use_input:
                for j in range(nr):
                    acc += B[t, i, j] * rs[t, j]
            xn[i] = acc
        if t + 1 < N:
            Tn = T[t + 1]
            for i in range(n):
                acc = 0.0
                for j in range(n):
                    acc += Tn[i, j] * xn[j]
                x[i] = acc
        else:
            x[:] = xn
    return out
