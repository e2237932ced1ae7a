"""Subspace trackers for section 1.2: API (the paper's table 1, the default), PAST and FAPI.

Each tracker follows the ``n``-dimensional principal subspace of ``R(k) = beta R(k-1) + z(k) z(k)^T``
and keeps a basis ``W(k)`` (``mM x n``) and an ``n x n`` matrix (``Z`` for API/FAPI, ``P`` for PAST,
both approximations of the inverse of the projected covariance ``W^T R W``).

- API (Badeau et al. 2003; table 1 of the paper, step 4 read ``e = z - W s``): the orthonormalising
  ``Theta = (I + |e|^2 g g^T)^(-1/2)`` is computed in closed form (a rank-one correction of ``I``: its
  eigenvalues are ``1/sqrt(1 + |e|^2 |g|^2)`` along ``g`` and 1 elsewhere), then steps 6 and 7 as printed,
  ``O(mM n^2)`` a step.
- FAPI (Badeau, David, Richard 2005, table I): the same iteration rewritten with rank-one updates only,
  ``O(mM n)`` a step; equal to API while ``W`` is orthonormal.
- PAST (Yang 1995): projection approximation, ``W`` only approximately orthonormal.
- TREND (``"trend"``, PAST with a linearly drifting basis; added for the tracking lag, see below).

Tracking lag and the ``trend`` tracker. The exponentially weighted covariance of API/PAST/FAPI weights
sample ``k - j`` by ``beta^j``: for a subspace that drifts, ``W(k)`` is the subspace of about
``beta / (1 - beta)`` samples ago (49 at beta = 0.98; measured on the two-link arm the whole pipeline
trails the truth by ~95 samples, docs/subspace.md). PAST is the least-squares fit
``W(k) = argmin sum_j beta^(k-j) |z(j) - W s(j)|^2`` with ``s(j) = W(j-1)^T z(j)``; ``trend`` fits
instead a basis that drifts linearly over the window, ``W(j) = W0 + (j - k) W1`` (regressor
``phi(j) = [s(j); (j - k) s(j)]``, ``2n`` unknowns per row), and reports ``W0``, the basis *at sample k*.
This is the double-exponential (Brown / Holt) correction applied where it is exact: to the raw data of a
linear regression, so a linearly drifting subspace is followed without lag, whatever the energy of the
state along it. (The same correction applied to the tracked covariance fails: within a memory shorter
than a period of the slow mode the state's energies along the subspace fluctuate and the extrapolated
covariance loses a direction; applied to already-smoothed estimates (poles, ``A``) it extrapolates a
lagged slope.) As the time index of every past regressor moves by one each sample,
``phi(j) -> T phi(j)`` with ``T = [[I, 0], [-I, I]]``, so the information ``Phi = sum beta^(k-j) phi phi^T``
and the cross-term ``Cz = sum beta^(k-j) z phi^T`` update exactly as
``Phi <- beta T Phi T^T + phi phi^T`` and ``Cz <- beta Cz T^T + z phi^T``, and ``[W0 W1] = Cz Phi^-1``
(a ``2n x 2n`` solve), ``O(mM n^2)`` a step. The price is noise: the end point of a linear fit has
about 2.5 times the variance of the window's mean. With a ``horizon`` h the tracker also hands on
``W0 + h W1``, the basis extrapolated h samples ahead, to compensate the part of the lag that comes after
the tracker (the Hankel column's centre and the finite-memory projection, ~30 samples on the arm at
M = 20); the next step still projects on ``W0``.

All steps are numba kernels that work in place; :class:`SubspaceTracker` is the Python interface.
"""

from __future__ import annotations

import numpy as np
from numba import njit

_FM = {"reassoc", "contract", "arcp"}  # SIMD reductions; no nnan/ninf assumptions

__all__ = ["TRACKERS", "SubspaceTracker", "api_step", "fapi_step", "past_step", "tracker_step", "trend_init",
           "trend_step"]

TRACKERS = {"api": 0, "past": 1, "fapi": 2, "trend": 3}
TREND = 3


@njit(cache=True, fastmath=_FM)
def _symmetrise(Z: np.ndarray) -> None:
    n = Z.shape[0]
    for i in range(n):
        for j in range(i + 1, n):
            v = 0.5 * (Z[i, j] + Z[j, i])
            Z[i, j] = v
            Z[j, i] = v


@njit(cache=True, fastmath=_FM)
def api_step(W: np.ndarray, Z: np.ndarray, x: np.ndarray, beta: float) -> None:
    """One API iteration (table 1, steps 1-7), in place on ``W`` (``mM x n``) and ``Z`` (``n x n``).

    ``Theta = I + a g g^T`` and ``Theta^-1 = I + b g g^T`` (step 5 in closed form), so steps 6 and 7 are
    applied as the rank-one products they are, without forming ``Theta``.
    """
    q, n = W.shape
    s = np.zeros(n)
    for j in range(n):  # 1) s = W^T z
        acc = 0.0
        for i in range(q):
            acc += W[i, j] * x[i]
        s[j] = acc
    h = np.zeros(n)  # 2) h = Z s
    for i in range(n):
        acc = 0.0
        for j in range(n):
            acc += Z[i, j] * s[j]
        h[i] = acc
    sh = 0.0
    for i in range(n):
        sh += s[i] * h[i]
    g = h / (beta + sh)  # 3)
    e2 = 0.0  # 4) e = z - W s (its norm; e itself is used row by row in step 7)
    for i in range(q):
        acc = x[i]
        for j in range(n):
            acc -= W[i, j] * s[j]
        e2 += acc * acc
    g2 = 0.0
    for i in range(n):
        g2 += g[i] * g[i]
    # 5) Theta = (I + |e|^2 g g^T)^(-1/2) = I + a g g^T, Theta^-1 = I + b g g^T, rho = |e|^2 |g|^2
    a = 0.0
    b = 0.0
    if g2 > 0.0:
        root = np.sqrt(1.0 + e2 * g2)
        a = (1.0 / root - 1.0) / g2
        b = (root - 1.0) / g2
    # 6) Z = (1/beta) Theta (I - g s^T) Z Theta^-1   (Theta symmetric)
    sZ = np.zeros(n)
    for j in range(n):
        acc = 0.0
        for i in range(n):
            acc += s[i] * Z[i, j]
        sZ[j] = acc
    X = np.empty((n, n))
    for i in range(n):
        for j in range(n):
            X[i, j] = Z[i, j] - g[i] * sZ[j]          # (I - g s^T) Z
    gX = np.zeros(n)
    for j in range(n):
        acc = 0.0
        for i in range(n):
            acc += g[i] * X[i, j]
        gX[j] = acc
    for i in range(n):
        for j in range(n):
            X[i, j] += a * g[i] * gX[j]               # Theta (...)
    Xg = np.zeros(n)
    for i in range(n):
        acc = 0.0
        for j in range(n):
            acc += X[i, j] * g[j]
        Xg[i] = acc
    for i in range(n):
        for j in range(n):
            Z[i, j] = (X[i, j] + b * Xg[i] * g[j]) / beta  # (...) Theta^-1 / beta
    _symmetrise(Z)
    # 7) W = (W + e g^T) Theta: row_i = W_i + e_i g, then row_i + a (row_i . g) g
    for i in range(q):
        ei = x[i]
        for j in range(n):
            ei -= W[i, j] * s[j]
        dot = 0.0
        for j in range(n):
            W[i, j] += ei * g[j]
            dot += W[i, j] * g[j]
        for j in range(n):
            W[i, j] += a * dot * g[j]


@njit(cache=True, fastmath=_FM)
def fapi_step(W: np.ndarray, Z: np.ndarray, x: np.ndarray, beta: float) -> None:
    """One FAPI iteration (Badeau, David, Richard 2005, table I), ``O(mM n)``, in place."""
    q, n = W.shape
    y = np.zeros(n)
    for j in range(n):
        acc = 0.0
        for i in range(q):
            acc += W[i, j] * x[i]
        y[j] = acc
    h = Z @ y
    g = h / (beta + y @ h)
    eps2 = x @ x - y @ y
    if eps2 < 0.0:
        eps2 = 0.0
    g2 = g @ g
    root = np.sqrt(1.0 + eps2 * g2)
    tau = eps2 / (1.0 + eps2 * g2 + root)
    eta = 1.0 - tau * g2
    yp = eta * y + tau * g
    hp = Z.T @ yp
    epsv = (tau / eta) * (Z @ g - (hp @ g) * g)
    for i in range(n):
        for j in range(n):
            Z[i, j] = (Z[i, j] - g[i] * hp[j] + epsv[i] * g[j]) / beta
    _symmetrise(Z)
    for i in range(q):
        acc = 0.0
        for l in range(n):
            acc += W[i, l] * yp[l]
        ep = eta * x[i] - acc
        for j in range(n):
            W[i, j] += ep * g[j]


@njit(cache=True, fastmath=_FM)
def past_step(W: np.ndarray, P: np.ndarray, x: np.ndarray, beta: float) -> None:
    """One PAST iteration (Yang 1995), in place on ``W`` and ``P`` (``n x n``)."""
    q, n = W.shape
    y = np.zeros(n)
    for j in range(n):
        acc = 0.0
        for i in range(q):
            acc += W[i, j] * x[i]
        y[j] = acc
    h = P @ y
    g = h / (beta + y @ h)
    for i in range(n):
        for j in range(n):
            P[i, j] = (P[i, j] - g[i] * h[j]) / beta
    _symmetrise(P)
    for i in range(q):
        acc = 0.0
        for l in range(n):
            acc += W[i, l] * y[l]
        ei = x[i] - acc
        for j in range(n):
            W[i, j] += ei * g[j]


def trend_init(W: np.ndarray, prior: float = 1e-3) -> tuple[np.ndarray, np.ndarray]:
    """Initial ``(Cz, Phi)`` of the ``trend`` tracker: ``W0 = W``, ``W1 = 0``, worth ``prior`` samples.

    Parameters
    ----------
    W : ndarray, shape (mM, n)
        Initial basis.
    prior : float
        Prior information on both the basis and its drift.

    Returns
    -------
    Cz : ndarray, shape (mM, 2n)
    Phi : ndarray, shape (2n, 2n)
    """
    q, n = W.shape
    Phi = np.eye(2 * n) * prior
    Cz = np.zeros((q, 2 * n))
    Cz[:, :n] = W * prior
    return Cz, Phi


@njit(cache=True, fastmath=_FM)
def trend_step(W: np.ndarray, Cz: np.ndarray, Phi: np.ndarray, x: np.ndarray, beta: float,
               Wh: np.ndarray, horizon: float) -> None:
    """One step of the ``trend`` tracker (module doc), in place on ``W`` (= ``W0``), ``Cz``, ``Phi``.

    ``Wh`` receives the basis extrapolated ``horizon`` samples ahead, ``W0 + horizon W1`` (``W0`` itself
    when ``horizon`` is 0); ``W`` stays ``W0``, the basis the next step projects on.
    """
    q, n = W.shape
    n2 = 2 * n
    s = np.zeros(n)
    for j in range(n):  # s = W0(k-1)^T z  (projection approximation, as PAST)
        acc = 0.0
        for i in range(q):
            acc += W[i, j] * x[i]
        s[j] = acc
    # time shift of every past regressor: Phi <- beta T Phi T^T, Cz <- beta Cz T^T, T = [[I, 0], [-I, I]]
    # (the new regressor is phi(k) = [s; 0]: it adds to the first blocks only)
    for i in range(q):
        for j in range(n):
            c0 = Cz[i, j]
            c1 = Cz[i, n + j]
            Cz[i, j] = beta * c0 + x[i] * s[j]
            Cz[i, n + j] = beta * (c1 - c0)
    for a in range(n):
        for b in range(n):
            p00 = Phi[a, b]
            p01 = Phi[a, n + b]
            p10 = Phi[n + a, b]
            p11 = Phi[n + a, n + b]
            Phi[a, b] = beta * p00 + s[a] * s[b]
            Phi[a, n + b] = beta * (p01 - p00)
            Phi[n + a, b] = beta * (p10 - p00)
            Phi[n + a, n + b] = beta * (p11 - p01 - p10 + p00)
    _symmetrise(Phi)
    # W0 = Cz (Phi^-1)[:, :n], W1 = Cz (Phi^-1)[:, n:]: Cholesky of Phi (symmetric positive definite),
    # solve for the columns of the inverse that are needed (2n x n each), then mM x 2n x n products
    L = np.zeros((n2, n2))
    for j in range(n2):
        d = Phi[j, j]
        for l in range(j):
            d -= L[j, l] * L[j, l]
        d = np.sqrt(d) if d > 0.0 else 1e-300
        L[j, j] = d
        for i in range(j + 1, n2):
            acc = Phi[i, j]
            for l in range(j):
                acc -= L[i, l] * L[j, l]
            L[i, j] = acc / d
    n_cols = n2 if horizon != 0.0 else n
    X = np.zeros((n2, n_cols))
    for c in range(n_cols):
        for j in range(n2):  # forward: L y = e_c
            acc = 1.0 if j == c else 0.0
            for l in range(j):
                acc -= L[j, l] * X[l, c]
            X[j, c] = acc / L[j, j]
        for j in range(n2 - 1, -1, -1):  # backward: L^T x = y
            acc = X[j, c]
            for l in range(j + 1, n2):
                acc -= L[l, j] * X[l, c]
            X[j, c] = acc / L[j, j]
    for i in range(q):
        for j in range(n):
            acc = 0.0
            for l in range(n2):
                acc += Cz[i, l] * X[l, j]
            W[i, j] = acc
    if horizon == 0.0:
        Wh[:, :] = W
        return
    for i in range(q):
        for j in range(n):
            acc = 0.0
            for l in range(n2):
                acc += Cz[i, l] * X[l, n + j]
            Wh[i, j] = W[i, j] + horizon * acc


@njit(cache=True, fastmath=_FM)
def tracker_step(code: int, W: np.ndarray, Z: np.ndarray, x: np.ndarray, beta: float) -> None:
    """Dispatch one step by tracker code (see ``TRACKERS``; ``trend`` has its own state: ``trend_step``)."""
    if code == 0:
        api_step(W, Z, x, beta)
    elif code == 1:
        past_step(W, Z, x, beta)
    else:
        fapi_step(W, Z, x, beta)


class SubspaceTracker:
    """One interface for the three trackers.

    Parameters
    ----------
    name : {"api", "past", "fapi", "trend"}
        Tracker.
    dim : int
        Dimension of the tracked vectors (``mM``).
    order : int
        Subspace dimension ``n``.
    forgetting : float
        ``beta`` in (0, 1].
    W0 : ndarray, optional
        Initial basis; default ``[I_n; 0]`` (table 1).
    """

    def __init__(self, name: str, dim: int, order: int, forgetting: float = 0.98,
                 W0: np.ndarray | None = None) -> None:
        if name not in TRACKERS:
            raise ValueError(f"tracker must be one of {sorted(TRACKERS)}; got {name!r}")
        if not 0 < order <= dim:
            raise ValueError(f"order must be between 1 and {dim}; got {order}")
        self.name = name
        self.code = TRACKERS[name]
        self.forgetting = float(forgetting)
        self.W = np.zeros((dim, order)) if W0 is None else np.array(W0, dtype=float)
        if W0 is None:
            self.W[:order, :order] = np.eye(order)
        self.Z = np.eye(order)
        if self.code == TREND:
            self.Cz, self.Phi = trend_init(self.W)
            self._Wh = np.empty_like(self.W)  # trend_step's extrapolated basis (unused here: horizon 0)

    def update(self, z: np.ndarray) -> np.ndarray:
        """Feed one vector z(k); return the updated basis ``W(k)``."""
        x = np.ascontiguousarray(z, dtype=float)
        if self.code == TREND:
            trend_step(self.W, self.Cz, self.Phi, x, self.forgetting, self._Wh, 0.0)
        else:
            tracker_step(self.code, self.W, self.Z, x, self.forgetting)
        return self.W

    @property
    def basis(self) -> np.ndarray:
        """The current basis ``W(k)`` (a view)."""
        return self.W
