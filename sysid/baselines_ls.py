"""The methods paper 001 compares FMLS against: plain LS, direct MSLS and COR-LS.

All three take the same record and orders as :func:`sysid.fmls` and return the same model shape
(:class:`sysid.arx.ArxModel`; MSLS returns :class:`sysid.fmls.FmlsModel`). They are written the
straightforward way, with explicit regressor matrices, so that they serve as independent references
for FMLS and as timing baselines (``bench/fmls.py``).

- :func:`ls_arx` -- plain least squares on ``A y = B u + eps`` (biased under coloured noise).
- :func:`msls` -- direct multi-step least squares (Hsia's MSLS, the paper's reference [1]): LS of the
  auxiliary model ``E y = F u + e`` of order ``m + n`` with the ``(N - t0) x 2(m + n)`` regressor ``Phi``
  (eq 8, ``numpy.linalg.lstsq``), then LS of ``G theta = g`` (eq 19) with ``G`` built explicitly.
- :func:`pem_ararx` -- the prediction-error ARARX fit ``A y = B u + e / C`` the straightforward way:
  the residual vector ``eps = C (A y - B u)`` and its Jacobian built from the data with
  ``scipy.signal.lfilter``, minimised jointly in ``a, b, c`` by ``scipy.optimize.least_squares`` (trust
  region) from several starts: the independent reference for :func:`sysid.fmls` with ``refine="pem"``
  (which works on the correlation sums' square root by variable projection).
- :func:`cor_ls` -- COR-LS, "correlation analysis + least squares", the two-step method of Isermann's
  comparison of identification methods (the paper's reference [3], Isermann et al., Automatica 10,
  1974). What is implemented:

  1. sample correlation functions ``phi_uu(tau) = (1/N) sum_k u(k) u(k+tau)`` and
     ``phi_uy(tau) = (1/N) sum_k u(k) y(k+tau)`` (biased estimates, sums over the overlap);
  2. multiplying ``y(k) + sum_i a_i y(k-i) = sum_j b_j u(k-d-j) + noise`` by ``u(k - tau)`` and taking
     expectations removes the noise (uncorrelated with the input) for *every* lag:
     ``phi_uy(tau) + sum_{i=1}^n a_i phi_uy(tau - i) = sum_{j=0}^{n-1} b_j phi_uu(tau - d - j)``;
  3. these equations for ``tau = tau_min .. tau_max`` are stacked and solved by least squares.

  It is an instrumental-variable method whose instruments are the delayed inputs ``u(k - tau)``,
  combined by least squares over more lags than parameters (not the square IV normal equations).
  Default lags ``tau = 0 .. 4n + d + 4`` (where the cross-correlation of a stable plant still carries
  its dynamics), overridable with ``lags``. The paper's reference [1] (Hsia, *System identification:
  least-squares methods*, Chinese translation pp. 113-120) is the source of MSLS; its text was not
  available to this implementation, so the COR-LS form above follows Isermann's definition.
"""

from __future__ import annotations

import numpy as np
import scipy.optimize
import scipy.signal

from sysid._validation import siso_record
from sysid.arx import ArxModel, regressor_matrix
from sysid.fmls import RUU_DIRECT, FmlsModel, _check_orders

__all__ = ["cor_ls", "ls_arx", "msls", "pem_ararx", "regressor_matrix"]


def ls_arx(u: np.ndarray, y: np.ndarray, *, order: int, delay: int = 1, dt: float = 1.0) -> ArxModel:
    """Plain least squares ARX fit with an explicit regressor matrix.

    Parameters
    ----------
    u, y : array_like
        Input and output records.
    order : int
        ``n`` (``na = nb = n``).
    delay : int
        Input delay in samples.
    dt : float
        Sample time in seconds.

    Returns
    -------
    ArxModel
        ``a``, ``b``, and ``loss`` = mean squared equation error over ``t = max(n, d+n-1) .. N-1``.
    """
    u, y = siso_record(u, y)
    n, _, d = _check_orders(order, 0, delay)
    t0 = max(n, d + n - 1)
    Phi = regressor_matrix(u, y, n, n, d, t0)
    theta, *_ = np.linalg.lstsq(Phi, y[t0:], rcond=None)
    res = y[t0:] - Phi @ theta
    return ArxModel(
        order=n,
        a=np.concatenate([[1.0], theta[:n]]),
        b=theta[n:],
        delay=d,
        loss=float(np.mean(res * res)),
        dt=dt,
    )


def _direct_noise_model(
    u: np.ndarray, y: np.ndarray, a: np.ndarray, b: np.ndarray, delay: int, m: int
) -> tuple[np.ndarray, np.ndarray]:
    """AR(m) model ``C`` of the equation error ``w = A y - B u`` by LS with a lag matrix; ``eps = C w``."""
    w = ArxModel(order=a.size - 1, a=a, b=b, delay=delay).one_step_residuals(u, y)
    if m == 0:
        return np.array([1.0]), w
    Wm = np.column_stack([-w[m - k : w.size - k] for k in range(1, m + 1)])
    c_tail, *_ = np.linalg.lstsq(Wm, w[m:], rcond=None)
    return np.concatenate([[1.0], c_tail]), w[m:] - Wm @ c_tail


def _g_matrix(e: np.ndarray, f: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """``G``, ``g`` of eq 19: rows ``k = 1..p+n`` of ``A F = B E`` (``e = [1, e1..ep]``, ``f = [f1..fp]``)."""
    p = f.size
    ee = np.concatenate([e, np.zeros(n)])  # e_0 .. e_{p+n}
    ff = np.concatenate([[0.0], f, np.zeros(n)])  # f_0 .. f_{p+n}
    G = np.zeros((p + n, 2 * n))
    for k in range(1, p + n + 1):
        for i in range(1, n + 1):
            if k - i >= 0:
                G[k - 1, i - 1] = -ff[k - i]
                G[k - 1, n + i - 1] = ee[k - i]
    g = ff[1 : p + n + 1]
    return G, g


def msls(
    u: np.ndarray,
    y: np.ndarray,
    *,
    order: int,
    noise_order: int,
    delay: int = 1,
    dt: float = 1.0,
    residuals: bool = True,
) -> FmlsModel:
    """Direct multi-step least squares (MSLS) with regressor matrices (paper 001, eqs 8 and 18-19).

    Parameters
    ----------
    u, y : array_like
        Input and output records.
    order, noise_order : int
        ``n`` and ``m``; the auxiliary model has order ``p = m + n``.
    delay : int
        Input delay in samples.
    dt : float
        Sample time in seconds.
    residuals : bool
        Also fit the AR noise model ``C`` of ``A y - B u`` (lag matrix, LS) and return the white
        residuals ``eps = C (A y - B u)`` and their mean square as ``loss``, as :func:`sysid.fmls` does.
        Without: ``c = [1]``, no residuals, ``loss`` = the auxiliary LS loss.

    Returns
    -------
    FmlsModel
        Same shape as :func:`sysid.fmls`, with ``estimator="msls"`` and ``ruu_path="direct_lstsq"``.
    """
    u, y = siso_record(u, y)
    n, m, d = _check_orders(order, noise_order, delay)
    p = n + m
    t0 = max(p, d + p - 1)
    Phi = regressor_matrix(u, y, p, p, d, t0)  # eq 8
    alpha, *_ = np.linalg.lstsq(Phi, y[t0:], rcond=None)
    aux_res = y[t0:] - Phi @ alpha
    e_coef = np.concatenate([[1.0], alpha[:p]])
    f_coef = alpha[p:]
    aux = ArxModel(order=p, a=e_coef, b=f_coef, delay=d, loss=float(np.mean(aux_res**2)), dt=dt)
    G, g = _g_matrix(e_coef, f_coef, n)  # eq 19
    theta, *_ = np.linalg.lstsq(G, g, rcond=None)  # eq 18
    a = np.concatenate([[1.0], theta[:n]])
    b = theta[n:]
    if residuals:
        c, eps = _direct_noise_model(u, y, a, b, d, m)
        loss = float(np.mean(eps * eps))
    else:
        c, eps, loss = np.array([1.0]), np.zeros(0), aux.loss
    return FmlsModel(
        order=n,
        a=a,
        b=b,
        delay=d,
        loss=loss,
        dt=dt,
        noise_order=m,
        c=c,
        auxiliary=aux,
        residuals=eps,
        ruu_path=RUU_DIRECT,
        window="exact",
        n_used=int(y.size - t0),
        estimator="msls",
    )


def _corr(x: np.ndarray, z: np.ndarray, tau: int) -> float:
    """``(1/N) sum_k x(k) z(k + tau)`` over the overlap (biased estimate)."""
    N = x.size
    if tau >= 0:
        return float(np.dot(x[: N - tau], z[tau:])) / N
    return float(np.dot(x[-tau:], z[: N + tau])) / N


def cor_ls(
    u: np.ndarray,
    y: np.ndarray,
    *,
    order: int,
    delay: int = 1,
    lags: tuple[int, int] | None = None,
    dt: float = 1.0,
) -> ArxModel:
    """COR-LS: least squares on the correlation-function equations (delayed-input instruments).

    Parameters
    ----------
    u, y : array_like
        Input and output records.
    order : int
        ``n``.
    delay : int
        Input delay in samples.
    lags : (int, int), optional
        ``(tau_min, tau_max)`` of the stacked equations
        ``phi_uy(tau) + sum a_i phi_uy(tau-i) = sum b_j phi_uu(tau-d-j)``; default ``(0, 4n + d + 4)``.
    dt : float
        Sample time in seconds.

    Returns
    -------
    ArxModel
        ``a``, ``b``; ``loss`` is the mean squared equation error ``A y - B u`` of the estimate.
    """
    u, y = siso_record(u, y)
    n, _, d = _check_orders(order, 0, delay)
    tmin, tmax = (0, 4 * n + d + 4) if lags is None else (int(lags[0]), int(lags[1]))
    if tmax - tmin + 1 < 2 * n:
        raise ValueError(f"COR-LS needs at least {2 * n} lags, got tau = {tmin}..{tmax}")
    # correlation functions over the lags the equations touch
    uy = {t: _corr(u, y, t) for t in range(tmin - n, tmax + 1)}
    uu_lags = range(tmin - d - n + 1, tmax - d + 1)
    uu = {t: _corr(u, u, abs(t)) for t in uu_lags}
    rows, rhs = [], []
    for tau in range(tmin, tmax + 1):
        rows.append([-uy[tau - i] for i in range(1, n + 1)] + [uu[tau - d - j] for j in range(n)])
        rhs.append(uy[tau])
    theta, *_ = np.linalg.lstsq(np.array(rows), np.array(rhs), rcond=None)
    a = np.concatenate([[1.0], theta[:n]])
    model = ArxModel(order=n, a=a, b=theta[n:], delay=d, dt=dt)
    w = model.one_step_residuals(u, y)
    return ArxModel(order=n, a=a, b=theta[n:], delay=d, loss=float(np.mean(w * w)), dt=dt)


def pem_ararx(
    u: np.ndarray,
    y: np.ndarray,
    *,
    order: int,
    noise_order: int,
    delay: int = 1,
    first_row: int | None = None,
    starts: int = 4,
    dt: float = 1.0,
) -> FmlsModel:
    """Prediction-error fit of ``A y = B u(t - delay) + e / C`` on data-level residuals.

    Parameters
    ----------
    u, y : array_like
        Input and output records.
    order, noise_order : int
        ``n`` and ``m``.
    delay : int
        Input delay in samples.
    first_row : int, optional
        First sample of the residuals ``eps(t) = C (A y - B u)(t)``, ``t = first_row .. N-1`` (default and
        minimum: ``n + m + max(delay - 1, 0)``, where every term is measured).
    starts : int
        Least squares with ``C = 1`` and ``starts - 1`` seeded random noise models ``C`` (roots inside
        the unit circle), each started with the LS of ``A, B`` prewhitened by that ``C``.
    dt : float
        Sample time in seconds.

    Returns
    -------
    FmlsModel
        The lowest end point, ``estimator="pem"``; ``loss`` is ``mean eps^2`` over the rows.
    """
    u, y = siso_record(u, y)
    n, m, d = _check_orders(order, noise_order, delay)
    t0 = n + m + max(d - 1, 0)
    t0 = t0 if first_row is None else max(t0, int(first_row))

    def split(x):
        return np.r_[1.0, x[:n]], x[n : 2 * n], np.r_[1.0, x[2 * n :]]

    def equation_error(x):
        a, b, _ = split(x)
        return scipy.signal.lfilter(a, [1.0], y) - scipy.signal.lfilter(np.r_[np.zeros(d), b], [1.0], u)

    def residuals(x):
        return scipy.signal.lfilter(split(x)[2], [1.0], equation_error(x))[t0:]

    def jacobian(x):
        # d eps / d a_i = (C y)(t - i), d eps / d b_j = -(C u)(t - d - j), d eps / d c_k = w(t - k)
        c = split(x)[2]
        yc, uc, w = scipy.signal.lfilter(c, [1.0], y), scipy.signal.lfilter(c, [1.0], u), equation_error(x)
        N = y.size
        cols = [yc[t0 - i : N - i] for i in range(1, n + 1)]
        cols += [-uc[t0 - d - j : N - d - j] for j in range(n)]
        cols += [w[t0 - k : N - k] for k in range(1, m + 1)]
        return np.column_stack(cols)

    def prewhitened_ls(c):
        yf, uf = scipy.signal.lfilter(c, [1.0], y), scipy.signal.lfilter(c, [1.0], u)
        Phi = regressor_matrix(uf, yf, n, n, d, t0)
        theta = np.linalg.lstsq(Phi, yf[t0:], rcond=None)[0]
        return np.concatenate([theta, c[1:]])

    rng = np.random.default_rng(0)
    x0s = [prewhitened_ls(np.r_[1.0, np.zeros(m)])]
    for _ in range(starts - 1 if m else 0):
        x0s.append(prewhitened_ls(np.real(np.poly(rng.uniform(-0.9, 0.9, m)))))
    best = None
    for x0 in x0s:
        sol = scipy.optimize.least_squares(residuals, x0, jac=jacobian, method="trf", x_scale="jac",
                                           xtol=1e-12, ftol=1e-12, gtol=1e-12, max_nfev=100 * (x0.size + 1))
        if best is None or sol.cost < best.cost:
            best = sol
    a, b, c = split(best.x)
    eps = residuals(best.x)
    return FmlsModel(order=n, a=a, b=b, delay=d, loss=float(np.mean(eps**2)), dt=dt, noise_order=m, c=c,
                     residuals=eps, n_used=int(eps.size), estimator="pem", refinement="pem")
