"""Section 2: the realisation {A(k), B(k), C(k)} from the tracked basis W(k), and pseudo-modal parameters.

- ``A(k) = pinv(W1(k)) W2(k)`` (eq 10): shift invariance of the extended observability matrix (eq 9),
  ``W1``/``W2`` the first/last ``m (M-1)`` rows; ``C(k)`` = the first ``m`` rows of ``W(k)``.
- ``B(k)``, two routes:

  * Markov route (eqs 17-19, any number of outputs): the projection matrix ``G = [Y U^+]`` of the
    preprocessing estimates the block-Toeplitz matrix of Markov parameters; its block ``(i, j)``, ``i > j``,
    is ``C A^(i-j-1) B = W_(i-j-1) B``. The paper's eq 19 uses the first block column
    (``B = pinv(W) O``); here all ``M (M-1) / 2`` blocks enter one least-squares fit, which averages the
    noise of the recursive ``G`` down.
  * direct route (eqs 20-21, outputs >= order): with ``x = C^+ y``, ``y(k+1) = C A C^+ y(k) + C B u(k)``
    (eq 15); a recursive least-squares fit of ``y(k+1)`` on ``[y(k); u(k)]`` gives ``Psi = C B`` and
    ``B = C^+ Psi``.

- Pseudo-modes (Liu 1997, "frozen time"): eigenvalues of ``A(k)``,
  ``lambda = exp((-zeta w_n +- j w_d) dt)``; :func:`pole_modes` converts with the conventions of
  :mod:`sysid.modes` (``frequency_hz`` = damped ``w_d / 2 pi``), vectorised over samples, and
  :func:`track_modes` keeps each mode on its own track.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from sysid.modes import continuous_poles

_FM = {"reassoc", "contract", "arcp"}  # SIMD reductions; no nnan/ninf assumptions

__all__ = ["markov_b", "matrix_root", "pole_modes", "shift_a", "track_modes"]


@njit(cache=True, fastmath=_FM)
def solve_small(A: np.ndarray, B: np.ndarray, X: np.ndarray) -> None:
    """``X = A^-1 B`` for a small square ``A`` (Gaussian elimination, partial pivoting), into ``X``.

    Avoids the per-call overhead of LAPACK on the 4 x 4 systems of the per-sample loop. A singular ``A``
    gives non-finite values, which the caller checks.
    """
    n = A.shape[0]
    k = B.shape[1]
    Mx = A.copy()
    for i in range(n):
        for j in range(k):
            X[i, j] = B[i, j]
    for c in range(n):
        piv = c
        best = abs(Mx[c, c])
        for i in range(c + 1, n):
            if abs(Mx[i, c]) > best:
                best = abs(Mx[i, c])
                piv = i
        if piv != c:
            for j in range(n):
                tmp = Mx[c, j]
                Mx[c, j] = Mx[piv, j]
                Mx[piv, j] = tmp
            for j in range(k):
                tmp = X[c, j]
                X[c, j] = X[piv, j]
                X[piv, j] = tmp
        d = Mx[c, c]
        for i in range(c + 1, n):
            f = Mx[i, c] / d
            for j in range(c, n):
                Mx[i, j] -= f * Mx[c, j]
            for j in range(k):
                X[i, j] -= f * X[c, j]
    for c in range(n - 1, -1, -1):
        d = Mx[c, c]
        for j in range(k):
            acc = X[c, j]
            for l in range(c + 1, n):
                acc -= Mx[c, l] * X[l, j]
            X[c, j] = acc / d


@njit(cache=True, fastmath=_FM)
def _dot(x: np.ndarray, y: np.ndarray) -> float:
    """``sum_i x[i] y[i]`` (``x`` and ``y`` 1-d views of equal length)."""
    acc = 0.0
    for i in range(x.shape[0]):
        acc += x[i] * y[i]
    return acc


@njit(cache=True, fastmath=_FM)
def shift_a(W: np.ndarray, m: int, A: np.ndarray, shift: int = 1) -> None:
    """``A^shift = pinv(W1) W2`` (eq 10 for ``shift = 1``) by the normal equations, into ``A``.

    ``W1``/``W2`` are ``W`` without its last/first ``shift`` block rows. A shift of ``d`` block rows gives
    ``A^d``; for heavily oversampled data (poles crowding ``z = 1``) it is far better conditioned, and
    :func:`matrix_root` takes the root.
    """
    q, n = W.shape
    off = shift * m
    lng = q - off
    Wt = np.empty((n, q))  # W^T: the products below are dot products over rows (long, vectorised)
    for i in range(q):
        for a in range(n):
            Wt[a, i] = W[i, a]
    gram = np.empty((n, n))
    rhs = np.empty((n, n))
    for a in range(n):
        x = Wt[a, :lng]
        for b in range(n):
            rhs[a, b] = _dot(x, Wt[b, off:])
            if b >= a:
                g = _dot(x, Wt[b, :lng])
                gram[a, b] = g
                gram[b, a] = g
    solve_small(gram, rhs, A)


def matrix_root(Ad: np.ndarray, d: int) -> np.ndarray:
    """Principal real ``d``-th root of a stack of real matrices (by eigendecomposition).

    Parameters
    ----------
    Ad : ndarray, shape (..., n, n)
        ``A^d``.
    d : int
        Root.

    Returns
    -------
    ndarray, shape (..., n, n)
        ``A`` with eigenvalues ``lambda^(1/d)`` on the principal branch (phase within ``+-pi/d``).
    """
    if d == 1:
        return Ad
    lam, V = np.linalg.eig(Ad)
    with np.errstate(divide="ignore", invalid="ignore"):
        root = np.abs(lam) ** (1.0 / d) * np.exp(1j * np.angle(lam) / d)
        A = (V * root[..., None, :]) @ np.linalg.inv(V)
    return np.real(A)


@njit(cache=True, fastmath=_FM)
def markov_b(W: np.ndarray, G: np.ndarray, m: int, r: int, M: int, B: np.ndarray) -> None:
    """``B`` from the Markov-parameter blocks of ``G`` (eqs 17-19, see module doc), into ``B`` (``n x r``).

    With forgetting, ``G = H + Gamma E`` (``E = R_xu R_uu^-1``, the finite-memory correlation of the state
    with the future inputs), so block column ``j`` of ``G`` is ``S_j B + W E_j`` with ``S_j`` the basis
    ``W`` shifted down by ``j + 1`` block rows. Projecting every block column off ``W`` removes the ``E``
    term exactly: ``B = argmin sum_j |Pi_perp(W) (G_j - S_j B)|^2`` over all ``M - 1`` block columns
    (measured: the first few columns alone give validation fits of -100 % and worse where all give 50-85 %).

    The normal equations ``sum_j S_j^T Pi S_j B = sum_j S_j^T Pi G_j`` are summed without forming a
    block twice: ``sum_j S_j^T S_j = sum_l (M - 1 - l) W_l^T W_l`` (block row ``l`` enters ``M - 1 - l``
    of the shifted bases); ``sum_j S_j^T G_j = sum_l W_l^T D_(l+1)`` with ``D_d`` the sum of the ``d``-th
    block diagonal of ``G`` below the main (``O(M^2 m r)`` additions, in the pass over ``G`` that forms
    ``V^T G``); with ``V = W R^-1`` (``W^T W = R^T R``) an orthonormal basis of ``span(W)``, the ``E``
    correction is ``- sum_j (V^T S_j)^T [V^T S_j, V^T G_j]``, ``V^T S_j`` the lag-``(j + 1)`` block
    cross-correlation of ``V`` and ``W``. ``O(M^2 m n (n + r))`` multiply-adds in loops over rows, columns
    or lags (never innermost over ``n``, ``m`` or ``r``), no small-matrix library calls. ``run_loop``
    solves this every ``markov_refresh(M)`` samples and carries ``B`` by the basis change in between
    (``_kernel``).
    """
    q, n = W.shape
    L = M - 1
    # every loop below runs over q, p or M (long, vectorised), never innermost over n, m or r
    Wt = np.empty((n, q))  # W^T: rows contiguous
    for i in range(q):
        for a in range(n):
            Wt[a, i] = W[i, a]
    wgt = np.empty(q)  # block row l enters L - l of the shifted bases S_j
    for i in range(q):
        wgt[i] = L - i // m
    gw = np.empty((n, n))
    gram = np.empty((n, n))  # sum_j S_j^T S_j = sum_l (L - l) W_l^T W_l
    for a in range(n):
        wa = Wt[a]
        for b in range(a, n):
            wb = Wt[b]
            acc = 0.0
            acc2 = 0.0
            for i in range(q):
                v = wa[i] * wb[i]
                acc += v
                acc2 += wgt[i] * v
            gw[a, b] = acc
            gw[b, a] = acc
            gram[a, b] = acc2
    # Cholesky W^T W = R^T R; V = W R^-1 is an orthonormal basis of span(W), Pi_perp = I - V V^T
    R = np.zeros((n, n))
    for j in range(n):
        d = gw[j, j]
        for k in range(j):
            d -= R[k, j] * R[k, j]
        d = np.sqrt(d) if d > 0.0 else 0.0  # a rank-deficient W: non-finite B, which the caller checks
        R[j, j] = d
        for b in range(j + 1, n):
            acc = gw[j, b]
            for k in range(j):
                acc -= R[k, j] * R[k, b]
            R[j, b] = acc / d
    Vt = np.empty((n, q))  # V^T = R^-T W^T, row by row (forward substitution)
    for a in range(n):
        va = Vt[a]
        va[:] = Wt[a]
        for k in range(a):
            f = R[k, a]
            vk = Vt[k]
            for i in range(q):
                va[i] -= f * vk[i]
        inv = 1.0 / R[a, a]
        for i in range(q):
            va[i] *= inv
    # one pass over the rows of G: Kv = V^T G (block columns 0 .. M-2), and the block-diagonal sums
    # D_e = sum_j G_(j+e, j) skewed into buf: row i of block row bi adds its first bi block columns at
    # buf[ii, (M - bi) r:], so block column bj lands at (M - (bi - bj)) r: D_e[ii] = buf[ii, (M - e) r:][:r]
    Lr = L * r
    Kv = np.zeros((n, Lr))
    buf = np.zeros((m, M * r))
    for i in range(q):
        g = G[i]
        for a in range(n):
            va = Vt[a, i]
            ka = Kv[a]
            for c in range(Lr):
                ka[c] += va * g[c]
        bi = i // m
        lo = (M - bi) * r
        dst = buf[i - bi * m, lo:]  # a view: no offset arithmetic in the loop
        for c in range(bi * r):
            dst[c] += g[c]
    rhs = np.empty((n, r))  # sum_j S_j^T G_j = sum_l W_l^T D_(l+1)
    for a in range(n):
        for c in range(r):
            acc = 0.0
            for l in range(L):
                for ii in range(m):
                    acc += W[l * m + ii, a] * buf[ii, (M - 1 - l) * r + c]
            rhs[a, c] = acc
    # the E correction: - sum_j Av_j^T Av_j and - sum_j Av_j^T Kv_j, Av_j = V^T S_j, the lag-(j + 1) block
    # cross-correlation of V and W: Av[b, a, j] = sum_i V[i + (j + 1) m, b] W[i, a]
    Av = np.empty((n, n, L))
    for b in range(n):
        for a in range(n):
            out = Av[b, a]
            for j in range(L):
                off = (j + 1) * m
                out[j] = _dot(Vt[b, off:], Wt[a, :q - off])
    Kc = np.empty((n, r, L))  # Kv_j columns with j contiguous
    for e in range(n):
        for j in range(L):
            for c in range(r):
                Kc[e, c, j] = Kv[e, j * r + c]
    for a in range(n):
        for b in range(a, n):
            acc = 0.0
            for e in range(n):
                acc += _dot(Av[e, a], Av[e, b])
            gram[a, b] -= acc
            gram[b, a] = gram[a, b]
        for c in range(r):
            acc = 0.0
            for e in range(n):
                acc += _dot(Av[e, a], Kc[e, c])
            rhs[a, c] -= acc
    solve_small(gram, rhs, B)


def pole_modes(poles: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Damped frequency (Hz), natural frequency (Hz) and damping ratio of z-plane poles, elementwise.

    Same conventions as :func:`sysid.modes.modes_from_poles`; poles on the real axis (including the
    negative real axis, which would otherwise read as a mode at Nyquist) give NaN.

    Parameters
    ----------
    poles : ndarray of complex
        Any shape.
    dt : float
        Sample time, s.

    Returns
    -------
    frequency_hz, natural_frequency_hz, damping_ratio : ndarray
        Same shape as ``poles``.
    """
    p = np.asarray(poles, dtype=complex)
    with np.errstate(divide="ignore", invalid="ignore"):
        s = continuous_poles(p, dt)
    return _modes_of(p, s)


def _modes_of(p: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`pole_modes` from the z-plane poles ``p`` and their s-plane images ``s``."""
    with np.errstate(divide="ignore", invalid="ignore"):
        wn = np.abs(s)
        real_axis = np.abs(p.imag) <= 1e-9 * np.maximum(1.0, np.abs(p))
        fd = np.where(real_axis, np.nan, np.abs(s.imag) / (2 * np.pi))
        fn = np.where(real_axis, np.nan, wn / (2 * np.pi))
        zeta = np.where(real_axis, np.nan, -s.real / wn)
    return fd, fn, zeta


def track_modes(
    poles: np.ndarray, dt: float, n_modes: int, start: int, *, max_fraction_nyquist: float = 0.95,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Assign the complex pole pairs of each sample to persistent mode tracks.

    Candidate pairs are the eigenvalues in the upper half-plane, off the real axis and below
    ``max_fraction_nyquist`` of Nyquist (a negative real eigenvalue, which would read as a mode at
    Nyquist, is never one). Tracks start at the first sample showing all pairs, sorted by damped
    frequency; later samples are matched to each track's anchor (a short average of its recent poles) by
    increasing relative s-plane distance, with a gate, so two modes do not swap and a pair that is
    briefly lost leaves NaN on its track instead of picking another eigenvalue (see ``_track``). Tracks
    are finally ordered by their mean damped frequency.

    Parameters
    ----------
    poles : ndarray, shape (N, n), complex
        Eigenvalues of ``A(k)`` per sample.
    dt : float
        Sample time, s.
    n_modes : int
        Number of tracks (``order // 2``).
    start : int
        First sample with a settled estimate.
    max_fraction_nyquist : float
        Candidates above this fraction of the Nyquist frequency are ignored.

    Returns
    -------
    frequency_hz, natural_frequency_hz, damping_ratio : ndarray, shape (N, n_modes)
        NaN before ``start`` and where a track has no candidate.
    """
    poles = np.asarray(poles, dtype=complex)
    with np.errstate(divide="ignore", invalid="ignore"):
        s = continuous_poles(poles, dt)
    fd, fn, zeta = _modes_of(poles, s)
    ok = np.isfinite(fd) & (poles.imag > 0) & (fd < max_fraction_nyquist * 0.5 / dt)
    s = np.where(ok, s, 0j)
    tr = _track(np.ascontiguousarray(s), np.ascontiguousarray(ok), int(n_modes), int(start))
    N = poles.shape[0]
    rows = np.arange(N)[:, None]
    valid = tr >= 0
    pick = np.where(valid, tr, 0)
    out = []
    for arr in (fd, fn, zeta):
        out.append(np.where(valid, arr[rows, pick], np.nan))
    with np.errstate(invalid="ignore"):
        cnt = valid.sum(axis=0)
        mean_f = np.where(cnt > 0, np.nansum(out[0], axis=0) / np.maximum(cnt, 1), np.inf)
    order = np.argsort(mean_f, kind="stable")
    return out[0][:, order], out[1][:, order], out[2][:, order]


@njit(cache=True)
def _track(s: np.ndarray, ok: np.ndarray, n_modes: int, start: int) -> np.ndarray:
    """Index into each row of ``s`` of the eigenvalue on each track (-1 when none).

    Tracks start together at the first sample that shows ``n_modes`` candidate pairs (sorted by
    frequency; partial start if no sample ever does). Each track keeps an anchor (a short exponential
    average of its accepted poles); candidates are matched to anchors greedily by increasing relative
    distance, and a candidate farther than ``GATE`` (relative) from a track's anchor is refused unless the
    track has been empty for ``REACQUIRE`` samples. So a transient spurious pair cannot capture a track
    and two close pairs during a transient do not swap the tracks.
    """
    GATE = 0.5
    REACQUIRE = 200
    KEEP = 0.8
    N, n = s.shape
    tr = -np.ones((N, n_modes), dtype=np.int64)
    anchor = np.zeros(n_modes, dtype=np.complex128)
    empty_for = np.zeros(n_modes, dtype=np.int64)
    k0 = -1
    need = n_modes
    for k in range(start, N):
        c = 0
        for i in range(n):
            if ok[k, i]:
                c += 1
        if c >= need:
            k0 = k
            break
    if k0 < 0:  # never all pairs at once: start with what the first sample with any pair shows
        for k in range(start, N):
            c = 0
            for i in range(n):
                if ok[k, i]:
                    c += 1
            if c > 0:
                k0 = k
                break
    if k0 < 0:
        return tr
    have = np.zeros(n_modes, dtype=np.bool_)
    # initial tracks, lowest frequency first
    cand = np.zeros(n, dtype=np.bool_)
    for i in range(n):
        cand[i] = ok[k0, i]
    for t in range(n_modes):
        bi = -1
        bf = np.inf
        for i in range(n):
            if cand[i] and s[k0, i].imag < bf:
                bf = s[k0, i].imag
                bi = i
        if bi < 0:
            break
        cand[bi] = False
        tr[k0, t] = bi
        anchor[t] = s[k0, bi]
        have[t] = True
    for k in range(k0 + 1, N):
        for i in range(n):
            cand[i] = ok[k, i]
        assigned = np.zeros(n_modes, dtype=np.bool_)
        for _ in range(n_modes):
            best = np.inf
            bt = -1
            bi = -1
            for t in range(n_modes):
                if assigned[t]:
                    continue
                for i in range(n):
                    if not cand[i]:
                        continue
                    if have[t]:
                        d = abs(s[k, i] - anchor[t]) / max(abs(anchor[t]), 1e-12)
                        if d > GATE and empty_for[t] < REACQUIRE:
                            continue
                    else:
                        d = 1e6 + s[k, i].imag  # a track never started takes what is left, low first
                    if d < best:
                        best = d
                        bt = t
                        bi = i
            if bt < 0:
                break
            assigned[bt] = True
            cand[bi] = False
            tr[k, bt] = bi
            if have[bt] and empty_for[bt] < REACQUIRE:
                anchor[bt] = KEEP * anchor[bt] + (1.0 - KEEP) * s[k, bi]
            else:
                anchor[bt] = s[k, bi]
            have[bt] = True
        for t in range(n_modes):
            if assigned[t]:
                empty_for[t] = 0
            else:
                empty_for[t] += 1
    return tr
