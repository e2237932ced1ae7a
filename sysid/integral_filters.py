"""Integration rules and the state-variable (Poisson-moment) filter for continuous-time identification.

Paper 003 integrates the differential equation ``sum_i a_i y^(i) = sum_j b_j u^(j)`` p times from rest so
that no derivative is taken (its eqs 4 and 9). That is the ``lambda = 0`` case of the state-variable filter
(SVF) ``F(s) = (lambda / (s + lambda))^p`` — a Poisson-moment functional of order p: applying
``(s / lambda)^i F(s)`` to y gives the i-th "filtered derivative" without differentiating. Both paths keep
the equation linear in the same coefficients,

    sum_i (a_i lambda^i) [(s/lambda)^i F] y = sum_j (b_j lambda^j) [(s/lambda)^j F] u + F e,

and so keep Theorem 1. With ``lambda = 0`` the operators are the repeated integrals ``1/s^(p-i)``.

Integration rule (``integration``):

- ``"spline"`` (default): the samples are joined by the not-a-knot cubic spline and the filter is applied
  to that spline *exactly* (the cascade's state transition over one sample interval is integrated in closed
  form through the matrix exponential of the cascade augmented with the cubic's derivative chain). For
  ``lambda = 0`` this is exact repeated integration of the spline. The spline interpolates with error
  ``O(h^4)``, so the filtered signals are ``O(h^4)`` accurate (the trapezoid rule is ``O(h^2)``), and unlike
  cumulative Simpson it needs no even number of intervals and extends unchanged to ``lambda > 0``.
- ``"trapezoid"``: the same exact filter applied to the piecewise-linear interpolant (for ``lambda = 0`` this
  is exactly the cumulative trapezoid rule). Kept as the baseline that the spline improves on.

The cascade is computed as ``Z_j = (g / (s + lambda))^j x`` for ``j = 1..p`` (``g = lambda``, or 1 for
plain integration) by one first-order recursion per stage (``scipy.signal.lfilter``), O(p N).
"""

from __future__ import annotations

from math import comb, factorial

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.linalg import expm
from scipy.ndimage import median_filter
from scipy.signal import lfilter

from sysid._validation import choice

__all__ = [
    "INTEGRATION_RULES",
    "cascade",
    "default_bandwidth_hz",
    "filtered_derivatives",
    "initial_condition_columns",
]

INTEGRATION_RULES = ("spline", "trapezoid")


def _local_polynomials(x: np.ndarray, dt: float, integration: str) -> np.ndarray:
    """Ascending coefficients ``c[m, k]`` of the interpolant ``sum_m c[m, k] tau^m`` on ``[t_k, t_k+dt]``."""
    if choice("integration", integration, INTEGRATION_RULES) == "spline":
        t = dt * np.arange(x.size)
        return CubicSpline(t, x, bc_type="not-a-knot").c[::-1]
    return np.vstack([x[:-1], np.diff(x) / dt])


def _stage_matrices(order: int, lam: float, dt: float, degree: int) -> tuple[np.ndarray, np.ndarray]:
    """Exact one-step transition of the cascade driven by a polynomial of the given degree.

    The cascade ``z_1' = -lam z_1 + g f``, ``z_j' = -lam z_j + g z_{j-1}`` is augmented with the chain
    ``v_m' = v_{m+1}`` (``v_0 = f``); ``expm`` of the augmented matrix gives ``Phi`` and the input matrix
    ``Gamma`` whose column m is the response to ``f(tau) = tau^m / m!``.
    """
    g = lam if lam > 0 else 1.0
    n = order + degree + 1
    Mx = np.zeros((n, n))
    for j in range(order):
        Mx[j, j] = -lam
        if j > 0:
            Mx[j, j - 1] = g
    Mx[0, order] = g
    for m in range(degree):
        Mx[order + m, order + m + 1] = 1.0
    E = expm(Mx * dt)
    return E[:order, :order], E[:order, order:]


def cascade(x: np.ndarray, dt: float, order: int, lam: float, integration: str = "spline") -> np.ndarray:
    """Filter a sampled signal through the cascade ``(g / (s + lam))^j``, ``j = 0..order``, from rest.

    Parameters
    ----------
    x : ndarray, shape (N,)
        Samples at ``t = 0, dt, 2 dt, ...``.
    dt : float
        Sample time in seconds.
    order : int
        Number of stages p.
    lam : float
        Filter pole in rad/s; 0 gives plain repeated integration (``g = 1``), otherwise ``g = lam``
        (unit DC gain per stage).
    integration : {"spline", "trapezoid"}
        Interpolant between samples (see the module docstring).

    Returns
    -------
    ndarray, shape (order + 1, N)
        Row j is the j-times filtered (integrated) signal; row 0 is ``x`` itself.
    """
    x = np.asarray(x, dtype=float)
    N = x.size
    c = _local_polynomials(x, dt, integration)
    degree = c.shape[0] - 1
    Phi, Gamma = _stage_matrices(order, lam, dt, degree)
    fact = np.array([factorial(m) for m in range(degree + 1)], dtype=float)
    G = Gamma @ (c * fact[:, None])  # (order, N-1): forcing of each stage over each interval
    Z = np.empty((order + 1, N))
    Z[0] = x
    rho = Phi[0, 0]
    drive = np.zeros(N)
    for i in range(order):
        drive[:-1] = G[i]
        for j in range(i):
            drive[:-1] += Phi[i, j] * Z[j + 1, :-1]
        drive[-1] = 0.0
        # z_i[k+1] = rho z_i[k] + drive[k], z_i[0] = 0
        Z[i + 1] = lfilter([0.0, 1.0], [1.0, -rho], drive)
    return Z


def filtered_derivatives(Z: np.ndarray, lam: float, p: int, upto: int) -> np.ndarray:
    """Columns for the derivatives 0..upto of the filtered equation of order p.

    Parameters
    ----------
    Z : ndarray, shape (p + 1, N)
        Output of :func:`cascade` with ``order = p``.
    lam : float
        The filter pole used for ``Z`` (0 = plain integration).
    p : int
        Filter order.
    upto : int
        Highest derivative wanted (``<= p``).

    Returns
    -------
    ndarray, shape (upto + 1, N)
        Row i is ``I^(p-i) x`` (``lam = 0``) or ``(s/lam)^i (lam/(s+lam))^p x`` (``lam > 0``), using
        ``(s/lam)^i = ((s+lam)/lam - 1)^i = sum_j C(i, j) (-1)^(i-j) ((s+lam)/lam)^j``.
    """
    rows = []
    for i in range(upto + 1):
        if lam == 0:
            rows.append(Z[p - i])
        else:
            col = np.zeros(Z.shape[1])
            for j in range(i + 1):
                col += comb(i, j) * (-1.0) ** (i - j) * Z[p - j]
            rows.append(col)
    return np.array(rows)


def initial_condition_columns(t: np.ndarray, lam: float, p: int, t_scale: float) -> np.ndarray:
    """Free columns spanning what unknown initial states add to the p-times filtered equation.

    With initial conditions, ``A(s) Y - B(s) U = P(s)`` with ``deg P <= p - 1``; filtered by
    ``(lam/(s+lam))^p`` (or integrated p times) this adds ``P(s) lam^p / (s+lam)^p`` (or ``P(s)/s^p``),
    which is spanned by ``(lam t)^m e^(-lam t) / m!`` (or ``(t / t_scale)^m / m!``), ``m = 0..p-1``.

    Parameters
    ----------
    t : ndarray, shape (N,)
        Sample times in seconds, from 0.
    lam : float
        The filter pole in rad/s (0 = plain integration).
    p : int
        Filter order (number of columns).
    t_scale : float
        Time scale of the polynomial columns under plain integration (keeps them of order 1).

    Returns
    -------
    ndarray, shape (p, N)
    """
    rows = []
    for m in range(p):
        if lam == 0:
            rows.append((t / t_scale) ** m / factorial(m))
        else:
            rows.append((lam * t) ** m * np.exp(-lam * t) / factorial(m))
    return np.array(rows)


def default_bandwidth_hz(y: np.ndarray, dt: float, *, fraction: float = 0.99, factor: float = 1.0) -> float:
    """Default SVF bandwidth: the frequency holding ``fraction`` of the output's power (times ``factor``).

    Garnier, Mensler & Richard (2003) recommend a state-variable-filter cut-off at, or a little above, the
    system's bandwidth: much lower and the filter removes the dynamics to be identified; much higher and
    it passes output noise into the top filtered derivative, which biases the equation-error estimate of a
    lightly damped system's damping and lets outliers through. The output's spectrum is where the
    system's passband shows in the data, so the frequency below which 99 % of the (mean-removed) output
    power lies is used. The spectrum is taken of the output after a 5-point running median (for this
    estimate only) so that isolated spikes, whose power is broadband, do not raise the bandwidth. The
    result is clipped to ``[10 / T_record, 0.1 / dt]`` Hz: long enough a record for the filter's memory
    (``~p / lambda``) to be short, and well inside the sample rate.

    Parameters
    ----------
    y : ndarray
        Output samples.
    dt : float
        Sample time in seconds.
    fraction : float
        Share of the output power below the bandwidth.
    factor : float
        Multiple of that frequency used as the cut-off.

    Returns
    -------
    float
        Bandwidth in Hz (the filter pole is ``lambda = 2 pi bandwidth_hz``).
    """
    y = np.asarray(y, dtype=float)
    N = y.size
    ym = median_filter(y, size=5, mode="nearest") if N >= 5 else y
    Y = np.fft.rfft((ym - ym.mean()) * np.hanning(N))
    power = np.abs(Y) ** 2
    power[0] = 0.0
    freqs = np.fft.rfftfreq(N, dt)
    total = power.sum()
    if total <= 0:
        f_bw = 0.1 / dt
    else:
        f_bw = float(freqs[min(freqs.size - 1, np.searchsorted(np.cumsum(power) / total, fraction))])
    lo, hi = 10.0 / (N * dt), 0.1 / dt
    return float(np.clip(factor * f_bw, lo, max(lo, hi)))
