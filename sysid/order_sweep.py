"""Order sweep: ARX least squares of every order 1..n_max with order selection (paper 000).

Wang, Shi, Cao, Dai, "Order recursive method of least square system identification and its application
to flight test", Acta Aeronautica et Astronautica Sinica 22(2), 2001 (``seeds/000_6abd56b46df6f520.txt``).

Model (eq 1, generalised to an input delay ``d``)::

    A(q^-1) y(t) = B(q^-1) u(t - d) + e(t),
    A = 1 + a1 q^-1 + ... + an q^-n,   B = b0 + b1 q^-1 + ... + b_{n-1} q^-(n-1)

With the regressor interleaved by lag (section 2)::

    phi_n(t) = [y(t-1), u(t-d), y(t-2), u(t-d-1), ..., y(t-n), u(t-d-n+1)],
    theta_n  = [-a1, b0, -a2, b1, ..., -an, b_{n-1}],

the order-n regressor is the first 2n columns of the order-(n+1) one. Writing ``v(t) = u(t - d + 1)`` and
``x(t) = [y(t), v(t)]``, block k of phi is ``x(t - k)``: the ARX problem of order n is the first row of the
two-channel linear prediction of ``x(t)`` from ``x(t-1..t-n)``, whose normal matrix is block Toeplitz in
the 2x2 blocks ``R(i) = E[x(t) x(t-i)^T] = [[r_y(i), r_yv(i)], [r_vy(i), r_v(i)]]`` (the paper's R_n, eq 3).

Two estimators (``method``):

``"levinson"`` (default, the paper's method)
    The correlations ``R(0..n_max)`` once, as biased sums over the whole record (the "windowed" or
    autocorrelation estimate ``R(i) = sum_s x(s) x(s-i)^T / sum_s w(s)^2`` over every available sample,
    ``s = max(d-1, 0) .. N-1``), by blocked matrix products in O(N n_max), never an N x 2n regressor. Then
    the block-Levinson (Whittle / Wiggins-Robinson) order recursion, eqs 4-9: from the order-n forward and
    backward predictors the order-(n+1) ones follow with two 2x2 solves, so the parameters and the loss of
    every order come in one pass. The loss is the (1,1) element of the forward error covariance that the
    recursion inverts anyway (section 3: ``J = (r_y(0) - V_n^T theta_n) / N``). The windowed correlations
    make the normal matrix exactly block Toeplitz and positive definite, so the recursion is stable.

    One departure from the paper: the record is multiplied by a split-cosine (Tukey) taper ``w`` with
    ``LEVINSON_TAPER = 0.05`` (a 2.5 % ramp at each end) before the correlations. Untapered, the windowed
    normal equations contain n pseudo-equations at each end that predict zero-padded samples; on a lightly
    damped system their residuals are hundreds of times the noise, and they bias both the parameters and
    the loss decrease with order (measured on a 2-mode flutter-like system, zeta = 0.02 / 0.05, SNR 10,
    N = 1e4: the true-order parameters 21 % off exact LS and BIC right in 3 of 100 runs; tapered: 0.06 %
    off and BIC right in 100 of 100).

    A second departure: the loss behind the criteria is each order's levinson ``theta`` scored on the
    data, the mean squared one-step error on the common range ``t0..N-1`` (computed from the exact Gram
    matrix, the same correlation sums plus end corrections; no regressor). The recursion's own ``J`` is
    that of the tapered, zero-padded record; at high SNR its end-effect share exceeds the noise and keeps
    falling with order, so BIC over-fitted (true order 2, N = 2000, equation noise 1 % of the output:
    order 8 chosen; scored on the data: order 2, as exact). ``J`` is kept for the a-posteriori check.

    Preferable for long records (N > ~50 n_max) and high n_max: cost O(N n_max + n_max^2). The remaining
    difference from exact least squares is of the order of the parameters' standard errors times the
    taper fraction, and it grows again for very lightly damped systems on short records.

``"exact"`` (the reference)
    Exact least squares of every nested order on one common sample range ``t = t0..N-1``,
    ``t0 = n_max + max(d - 1, 0)`` (every regressor of the largest order is measured there), so the losses
    of all orders are comparable. One triangular factor ``R`` of ``[Phi_{n_max}, y]`` gives every order:
    ``theta_n`` solves ``R[:2n, :2n] theta = R[:2n, -1]`` and the residual sum of squares is
    ``sum_{i >= 2n} R[i, -1]^2``. ``R`` comes from a QR factorization of the regressor for short records
    (``M (2 n_max + 1)^2 <= 2e7``: the most accurate): CholeskyQR2 (two Cholesky passes over matrix
    products, as accurate as Householder's up to a condition number of about 1e6 of the equilibrated
    ``[Phi y]``), or the Householder QR beyond that; and otherwise from the Cholesky factor of the exact
    Gram matrix ``[Phi y]^T [Phi y]``, built from the same O(N n_max) correlation sums plus end corrections
    (a 2x2 rank-one update per block along each diagonal), never forming Phi; if that Cholesky factor shows
    an ill-conditioned regressor (a relative pivot below 1e-4, where squaring the condition number costs
    real digits) the factor is recomputed from the regressor as for short records when affordable
    (``M (2 n_max + 1)^2 <= 2e9``).
    Preferable for short records (N < ~50 n_max, where levinson's end effects matter), for ill-conditioned
    (very smooth, lightly damped) records, for reproducing batch LS, and whenever the exact per-order loss
    is wanted; on well-conditioned long records it costs no more than levinson.

Sample ranges: exact uses the equations ``t = t0..N-1`` (``t0 = n_max + max(d-1, 0)``) for every order;
levinson estimates the parameters from every sample ``max(d-1, 0)..N-1`` (``..N-2`` for ``d = 0``) through
the windowed correlations and scores them on the same common range as exact. The result's ``sample_range``
and ``n_equations`` are those of the losses. Both fit in units of each channel's RMS (after
detrending), so the record's scale does not matter, and map the coefficients back.

Order selection (``criterion``, section 3): with ``V_n`` the loss, ``p = 2n`` parameters and ``M`` equations
(``M = N - t0`` for both methods)::

    FPE = V (M + p) / (M - p),   AIC = M ln V + 2 p,   BIC = M ln V + p ln M,
    F(n vs n+1) = ((V_n - V_{n+1}) / 2) / (V_{n+1} / (M - 2(n+1)))  ~  F(2, M - 2(n+1))   (Astrom).

``"aic"``, ``"fpe"``, ``"bic"`` pick the minimiser; ``"ftest"`` picks the smallest order n for which one
more order is not significant (p-value of n vs n+1 >= ``alpha``), or the largest order if every step is.
The criteria see each loss floored at ``LOSS_ROUNDING_FLOOR`` x the output's mean square: on a noise-free
record every order from the true one fits to rounding, and without the floor the pick among them was
whichever rounded lowest (7 of 20 seeds off); with it the smallest exact order wins, and a warning says the
record looks noise-free (the residual whiteness tests, run on rounding noise, are then not reported).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg
import scipy.signal
import scipy.special
from numpy.typing import ArrayLike
from scipy.linalg import blas, lapack

from sysid._jsonable import jsonable
from sysid._validation import choice, integer, number, signal, signal_2d, siso_record, varying
from sysid.arx import ArxFit, ArxModel, rms_scale, scaled_fit
from sysid.correlation import lagged_dot, lagged_products
from sysid.delay import DelayEstimate, estimate_delay
from sysid.fmls import FmlsModel, fmls_orders
from sysid.fmls import required_samples as fmls_required_samples
from sysid.fmls import sweep_notes as fmls_sweep_notes

__all__ = [
    "CRITERIA",
    "DETRENDS",
    "LEVINSON_TAPER",
    "MAX_ORDER_LIMIT",
    "AUTO_MAX_DELAY",
    "METHODS",
    "OrderSweepResult",
    "order_sweep",
    "required_samples",
]

MAX_ORDER_LIMIT = 100
METHODS = ("exact", "levinson")
CRITERIA = ("aic", "fpe", "bic", "ftest", "validation")
AUTO_MAX_DELAY = 30  # candidates 0..30 samples of delay="auto"
DETRENDS = ("mean", "linear", "none")
ESTIMATORS = ("ls", "fmls")

# levinson: a loss on the data that rises by more than this from one order to the next marks a breakdown
# of the recursion (smaller rises are normal beyond the true order: levinson is not LS on the data)
_LEVINSON_BREAKDOWN_RISE = 0.01
LEVINSON_TAPER = 0.05  # Tukey taper fraction of the record (2.5 % cosine ramp at each end) for levinson
_MAX_ABS_VALUE = 1e150  # larger samples would overflow their squared sums
# relative loss (x output RMS^2) below which a fit is exact to rounding: (1e-12 x the output RMS)^2
LOSS_ROUNDING_FLOOR = 1e-24
_QR_WORK_LIMIT = 2e7  # M (2 n_max + 1)^2 up to which "exact" factors the regressor itself (no Gram sums)
_QR_BLOCK = 8  # columns per compact-WY block of the Householder QR (geqrt; 8 was the fastest at 41 columns)
# CholeskyQR2 is used when the estimated 1-norm condition number of its first, column-equilibrated factor
# is at most this. Yamamoto, Nakatsukasa, Yanagisawa & Fukaya (ETNA 44, 2015) and Fukaya et al. (SISC 42,
# 2020): CholeskyQR2 is backward stable with O(u) orthogonality for kappa_2 <~ u^(-1/2) ~ 1e8. At 1e6 the
# first pass leaves Q1 orthogonal to about kappa^2 u ~ 1e-4, so the second pass factors a matrix of
# condition ~1, with room for the estimate's factor (dtrcon, 1-norm: within n of kappa_2) below 1e8.
_CHOLQR2_MAX_COND = 1e6
_GRAM_ILL_CONDITIONED = 1e-4  # smallest relative Cholesky pivot below which "exact" redoes the factor by QR
_QR_FALLBACK_LIMIT = 2e9  # ... if the QR costs at most this much (M (2 n_max + 1)^2; ~10 s on one core)
_RANK_TOL = {"qr": 1e-10, "gram": 1e-7}  # relative pivot below which a regressor column is dependent


# ==================================================================================================
# result
@dataclass(frozen=True, eq=False)
class OrderSweepResult:
    """Every order's ARX fit, the criteria and the selected model.

    Attributes
    ----------
    orders : ndarray of int
        ``min_order .. max_order``.
    loss : ndarray
        Mean squared one-step prediction error of each order (see the module notes for the sample range).
    criteria : dict
        ``"aic"``, ``"fpe"``, ``"bic"``, ``"ftest_p"`` -> ndarray over ``orders``; ``ftest_p[i]`` is the
        p-value of order ``orders[i]`` against ``orders[i] + 1`` (NaN for the last order).
    selected_order : int
        The order picked by ``criterion``.
    criterion, method, detrend : str
        The options used.
    n_samples : int
        Record length N.
    dt : float
        Sample time in s.
    delay : int
        Input delay in samples.
    alpha : float
        Significance level of the F-test selection and of the residual tests.
    n_equations : int
        Equations per order behind the criteria (``M``).
    sample_range : tuple of int
        First and last sample index of the equations behind the losses (the common range).
    solver : str
        ``"levinson"``, ``"cholesky-qr2"``, ``"qr"`` (Householder) or ``"gram-cholesky"`` (how the exact
        factor was obtained).
    models : list of ArxModel
        One per order.
    model : ArxFit
        The selected model with standard errors, diagnostics and curve arrays.
    rank_deficient_orders : tuple of int
        Orders that could not be solved reliably: exact, a numerically singular regressor (solved as
        minimum-norm least squares); levinson, orders beyond the point where rounding overtook the recursion
        (they repeat the last reliable order, so no criterion selects them).
    notes : tuple of str
        The cautions known when the sweep returns (selected order at the limit, singular orders, unstable
        model, a likely delay); :attr:`warnings` adds those of the residual tests and the simulation.
    noise_free : bool
        The selected order fits the record to rounding (the residual tests are then not reported).
    estimator : str
        ``"ls"`` (least squares, ``method`` says how) or ``"fmls"`` (paper 001: ``sysid.fmls`` of every
        order with ``refine="pem"``; ``loss`` is then the minimised white one-step error ``C (A y - B u)``).
    noise_order : int or None
        Order ``m`` of the AR noise model ``C`` under ``"fmls"`` (``None`` under ``"ls"``).
    """

    orders: np.ndarray
    loss: np.ndarray
    criteria: dict
    selected_order: int
    criterion: str
    method: str
    detrend: str
    n_samples: int
    dt: float
    delay: int
    alpha: float
    n_equations: int
    sample_range: tuple
    solver: str
    models: list
    model: ArxFit
    rank_deficient_orders: tuple = field(default=())
    notes: tuple = field(default=())
    noise_free: bool = False
    estimator: str = "ls"
    noise_order: int | None = None
    delay_estimate: DelayEstimate | None = None

    @property
    def warnings(self) -> tuple[str, ...]:
        """Plain-language cautions: :attr:`notes` plus a diverging simulation and failed residual tests
        (computed on first use, with the diagnostics they read)."""
        m = self.model
        out = list(self.notes)
        if not np.isfinite(m.fit_percent):
            out.append("the selected model's free-run simulation diverges: fit_percent is not reported")
        # residual tests on rounding noise say nothing about the model
        if not self.noise_free and not m.whiteness["passed"]:
            out.append("the residuals are not white (Ljung-Box): the ARX noise model does not fit the data")
        if not self.noise_free and not m.cross_correlation["passed"]:
            out.append("the residuals are correlated with past inputs: unmodelled input dynamics")
        return tuple(out)

    def to_dict(self) -> dict:
        """The JSON result document (no per-sample or frequency-response arrays: those are curves)."""
        doc = jsonable(
            {
                "orders": self.orders,
                "loss": self.loss,
                "criteria": self.criteria,
                "selected_order": self.selected_order,
                "criterion": self.criterion,
                "method": self.method,
                "detrend": self.detrend,
                "n_samples": self.n_samples,
                "dt": self.dt,
                "delay": self.delay,
                "alpha": self.alpha,
                "n_equations": self.n_equations,
                "sample_range": list(self.sample_range),
                "solver": self.solver,
                "rank_deficient_orders": list(self.rank_deficient_orders),
                "warnings": list(self.warnings),
                "estimator": self.estimator,
                "noise_order": self.noise_order,
                "delay_estimate": self.delay_estimate,
            }
        )
        doc["models"] = [m.to_dict() for m in self.models]  # JSON values already: not walked again
        doc["model"] = self.model.to_dict()
        return doc

    def curves(self) -> dict:
        """Curves in the service's shape: ``order_criteria`` plus the selected model's (``ArxFit.curves``)."""
        c = {
            "order_criteria": {
                "name": "order_criteria",
                "x_label": "order",
                "x": self.orders,
                "series": {"loss": self.loss, "aic": self.criteria["aic"], "fpe": self.criteria["fpe"],
                           "bic": self.criteria["bic"], "ftest_p": self.criteria["ftest_p"]},
            }
        }
        c.update(self.model.curves())
        return c

    def summary(self) -> str:
        """A plain-text report in the manner of statsmodels' ``summary()``."""
        m = self.model
        w = 78
        lines = ["=" * w, "ARX order sweep".center(w), "=" * w]
        info = [
            ("Method:", f"{self.method} ({self.solver})" if self.estimator == "ls" else
             f"fmls (m={self.noise_order})", "Samples:", str(self.n_samples)),
            ("Criterion:", self.criterion, "Equations:", str(self.n_equations)),
            ("Detrend:", self.detrend, "dt [s]:", f"{self.dt:g}"),
            ("Delay:", str(self.delay), "Orders:", f"{self.orders[0]}..{self.orders[-1]}"),
            ("Selected order:", str(self.selected_order), "alpha:", f"{self.alpha:g}"),
        ]
        for a, b, c, d in info:
            lines.append(f"{a:<16}{b:>22}   {c:<16}{d:>21}")
        lines.append("-" * w)
        lines.append(f"{'order':>5} {'loss':>13} {'FPE':>13} {'AIC':>13} {'BIC':>13} {'F-test p':>11}")
        for i, n in enumerate(self.orders):
            mark = " *" if n == self.selected_order else ""
            p = self.criteria["ftest_p"][i]
            ps = f"{p:11.4g}" if np.isfinite(p) else f"{'':>11}"
            cr = self.criteria
            lines.append(
                f"{n:>5} {self.loss[i]:13.6g} {cr['fpe'][i]:13.6g} {cr['aic'][i]:13.6g} "
                f"{cr['bic'][i]:13.6g} {ps}{mark}"
            )
        lines.append("-" * w)
        lines.append(f"{'':<10}{'coef':>14}{'std err':>14}{'t':>10}")
        # a: a1..a_na; b: b0.. of the one input, or b<j>_0.. of input j (a row of b per input)
        b_rows = np.atleast_2d(m.b)
        b_ses = np.atleast_2d(np.asarray(m.std_errors["b"], dtype=float))
        blocks = [("a", 1, m.a[1:], m.std_errors["a"])]
        blocks += [("b" if b_rows.shape[0] == 1 else f"b{j}_", 0, b_rows[j], b_ses[j])
                   for j in range(b_rows.shape[0])]
        for name, first, vals, ses in blocks:
            for i, (v, s) in enumerate(zip(vals, ses, strict=True)):
                t = v / s if s > 0 else float("nan")
                lines.append(f"{name + str(i + first):<10}{v:14.6g}{s:14.4g}{t:10.3g}")
        lines.append("-" * w)
        gains = ", ".join(f"{g:.6g}" for g in np.atleast_1d(m.dc_gain))
        lines.append(f"DC gain: {gains}    fit: {m.fit_percent:.2f} %    stable: {m.is_stable}")
        for md in m.modes:
            lines.append(
                f"mode: f = {md.frequency_hz:.6g} Hz (natural {md.natural_frequency_hz:.6g} Hz), "
                f"damping = {md.damping_ratio:.4g}"
            )
        wh, cc = m.whiteness, m.cross_correlation
        lines.append(
            f"Ljung-Box ({wh['lags']} lags): Q = {wh['statistic']:.4g}, p = {wh['p_value']:.4g} "
            f"-> {'white' if wh['passed'] else 'NOT white'}"
        )
        lines.append(
            f"Residual/input ({cc['lags']} lags): chi2 = {cc['statistic']:.4g}, p = {cc['p_value']:.4g} "
            f"-> {'independent' if cc['passed'] else 'correlated'}"
        )
        for note in self.warnings:
            lines.append(f"Warning: {note}")
        lines.append("=" * w)
        return "\n".join(lines)


# ==================================================================================================
# the two estimators
@dataclass(frozen=True, eq=False)
class _Fits:
    """Parameters and losses of orders 1..n_max from one estimator."""

    theta: list  # theta[n-1]: [-a1, b0, -a2, b1, ...] of order n
    loss: np.ndarray  # loss[n-1]
    n_equations: int
    sample_range: tuple
    solver: str
    covariance: object  # callable(n) -> (m n, m n) covariance of theta_n (m = 1 + inputs)
    rank_deficient: tuple = ()
    recursion_loss: np.ndarray | None = None  # levinson: the recursion's own J (tapered, windowed record)


def _as_inputs(u: np.ndarray, delay) -> tuple[np.ndarray, tuple[int, ...]]:
    """``u`` as ``(k, N)`` rows and ``delay`` as one int per input (a single input may come as ``(N,)``)."""
    U = np.atleast_2d(u)
    return U, tuple(int(d) for d in np.broadcast_to(np.asarray(delay), (U.shape[0],)))


def _channels(y: np.ndarray, U: np.ndarray, delays: tuple, *, pad_last: bool) -> tuple[np.ndarray, int]:
    """``X = [y(s), v_1(s), .., v_k(s)]``, ``v_i(s) = u_i(s - d_i + 1)``, from ``s_off = max(d_i - 1, 0)`` on.

    Block ``k`` of the regressor is ``x(t - k)``. For ``d_i = 0`` the last ``v_i`` would be ``u_i(N)``: it is
    zero-padded (``pad_last``, exact: it is never used) or the last sample is dropped (levinson).
    """
    n = y.size
    s_off = max(max(d - 1 for d in delays), 0)
    L = n - s_off
    X = np.zeros((1 + U.shape[0], L))
    X[0] = y[s_off:]
    for i, d in enumerate(delays):
        seg = U[i, s_off - d + 1 : s_off - d + 1 + L]
        X[1 + i, : seg.size] = seg
    if not pad_last and min(delays) == 0:
        X = X[:, :-1].copy()
    return X, s_off


def _theta_to_model(theta: np.ndarray, n: int, delay, loss: float, dt: float, n_inputs: int = 1,
                    offsets: tuple = (0.0, 0.0)) -> ArxModel:
    """``theta = [-a1, b_1(0), .., b_k(0), -a2, ...]`` (interleaved by lag) as an ``ArxModel``."""
    m = 1 + n_inputs
    a = np.empty(n + 1)
    a[0] = 1.0
    np.negative(theta[0::m], out=a[1:])
    if n_inputs == 1:  # the sweep's own arguments, already checked: no second pass of ArxModel's checks
        b0 = theta[1::m].copy()
        return ArxModel._checked(n, a, b0, int(delay), loss, dt, float(offsets[0]), offsets[1])
    b = np.reshape(theta, (n, m))[:, 1:].T.copy()
    return ArxModel(order=n, a=a, b=b, delay=delay, loss=float(loss), dt=dt, u_offset=offsets[0],
                    y_offset=offsets[1])


def _ab_covariance(cov_theta: np.ndarray, n: int, n_inputs: int) -> np.ndarray:
    """Covariance of ``[a1..an, b_1(0..n-1), .., b_k(0..n-1)]`` from that of the interleaved ``theta``."""
    m = 1 + n_inputs
    order = [j * m for j in range(n)] + [j * m + 1 + i for i in range(n_inputs) for j in range(n)]
    sign = np.r_[-np.ones(n), np.ones(n * n_inputs)]  # theta holds -a
    return cov_theta[np.ix_(order, order)] * sign[:, None] * sign[None, :]


def _levinson_fits(y: np.ndarray, U: np.ndarray, n_max: int, delays: tuple) -> _Fits:
    """Block-Levinson (Whittle) recursion on windowed correlations of tapered data: paper 000, eqs 4-9.

    With ``k`` inputs the blocks are ``(1 + k) x (1 + k)`` (the multichannel Whittle recursion).
    """
    U, delays = _as_inputs(U, delays)
    X, s_off = _channels(y, U, delays, pad_last=False)
    mc = X.shape[0]
    L = X.shape[1]
    # Split-cosine taper of the record ends (see LEVINSON_TAPER): the windowed normal equations include
    # n pseudo-equations at each end that predict zero-padded samples; untapered, their large residuals
    # bias a lightly damped fit badly. Tapered, the estimate stays within ~0.1 % of exact LS at N = 1e4.
    # scipy.signal.windows.tukey(L, LEVINSON_TAPER), applied in place to the two ramps only
    r = int(np.floor(LEVINSON_TAPER * (L - 1) / 2.0)) + 1 if LEVINSON_TAPER > 0 else 0
    ramp = 0.5 * (1.0 + np.cos(np.pi * (-1.0 + 2.0 * np.arange(r) / (LEVINSON_TAPER * (L - 1)))))
    X[:, :r] *= ramp  # X is a fresh copy (_channels)
    X[:, L - r :] *= ramp[::-1]
    w2 = (L - 2 * r) + 2.0 * float(np.sum(ramp**2))
    w4 = (L - 2 * r) + 2.0 * float(np.sum(ramp**4))
    n_eff = int(round(w2**2 / w4))  # equivalent number of equally weighted samples
    C = lagged_products(X, n_max)  # C[p, q, i] = sum_s x_p(s) x_q(s - i), tapered x
    R = np.moveaxis(C, 2, 0) / w2  # R[i] = E[x(t) x(t-i)^T], the paper's 2x2 blocks R(i)

    # Forward predictor x(t) = sum_k A_k x(t-k) + f(t)   (paper: R_{T,n}, eq 9 takes its first row)
    # Backward predictor x(t) = sum_k B_k x(t+k) + b(t)  (paper: R_{S,n})
    A = np.zeros((0, mc, mc))
    Bk = np.zeros((0, mc, mc))
    Pf = R[0].copy()  # forward error covariance  R_1 - T_n^T R_{T,n}  (section 3: its (1,1) is the loss)
    Pb = R[0].copy()  # backward error covariance R_1 - S_n^T R_{S,n}
    theta: list[np.ndarray] = []
    loss = np.empty(n_max)
    unreliable: tuple = ()
    for n in range(n_max):
        # innovation of the new lag: Delta = R(n+1) - sum_k A_k R(n+1-k)   (eqs 5, 7-8 numerators)
        Delta = R[n + 1] - np.einsum("kij,kjl->il", A, R[n:0:-1]) if n else R[1].copy()
        A_new = np.linalg.solve(Pb.T, Delta.T).T  # eq 8: new forward coefficient, 2x2 solve
        B_new = np.linalg.solve(Pf.T, Delta).T  # eq 7: new backward coefficient, 2x2 solve
        # eq 6: update the lower-order coefficients
        A_next = np.concatenate([A - A_new @ Bk[::-1], A_new[None]])
        B_next = np.concatenate([Bk - B_new @ A[::-1], B_new[None]])
        Pf_next = Pf - A_new @ Delta.T
        Pb_next = Pb - B_new @ Delta
        if not _still_positive(Pf_next, Pb_next, Pf, R[0]):
            # Rounding has overtaken the recursion (an ill-conditioned record: the error covariances are
            # no longer positive, or the loss rose). The remaining orders repeat the last reliable one.
            for j in range(n, n_max):
                theta.append(np.concatenate([theta[-1], np.zeros(mc * (j + 1) - theta[-1].size)])
                             if theta else np.zeros(mc * (j + 1)))
                loss[j] = loss[j - 1] if j else R[0][0, 0]
            unreliable = tuple(range(n + 1, n_max + 1))
            break
        A, Bk, Pf, Pb = A_next, B_next, Pf_next, Pb_next
        theta.append(A[:, 0, :].ravel().copy())  # eq 9: first row, [-a_k, b_{k-1}] per lag
        loss[n] = Pf[0, 0]

    # The criteria need the loss as the issue defines it, the mean squared one-step prediction error on
    # the data. The recursion's J (above) is that of the tapered, zero-padded record: at high SNR its
    # end-effect share exceeds the noise and keeps falling with order, so BIC over-fits (N = 2000, noise
    # 1 % of the output: order 8 for a true 2). Each order's levinson theta is therefore scored on the
    # common range t0..N-1 with the exact Gram matrix (same correlation sums, O(N n_max) + O(n^2) per
    # order, no regressor): loss_n = (y^T y - 2 theta^T Phi^T y + theta^T Phi^T Phi theta) / M.
    N = y.size
    t0 = n_max + s_off
    M = N - t0
    Ga = _exact_gram(y, U, n_max, delays)
    data_loss = np.empty(n_max)
    for n, th in enumerate(theta, start=1):
        k = mc * n
        data_loss[n - 1] = (Ga[-1, -1] - 2.0 * th @ Ga[:k, -1] + th @ Ga[:k, :k] @ th) / M
    rising = np.flatnonzero(data_loss[1:] > data_loss[:-1] * (1 + _LEVINSON_BREAKDOWN_RISE))
    if rising.size and (not unreliable or rising[0] + 2 < unreliable[0]):
        # One more lag made the fit on the data worse: rounding (or the windowing bias of an
        # ill-conditioned record) has overtaken the recursion. Later orders repeat the last good one.
        unreliable = tuple(range(int(rising[0]) + 2, n_max + 1))
    for n in unreliable:
        theta[n - 1] = np.concatenate([theta[n - 2], np.zeros(mc)])
        data_loss[n - 1] = data_loss[n - 2]

    def covariance(n: int) -> np.ndarray:
        # cov(theta) = sigma^2 (Phi^T Phi)^-1, Phi^T Phi ~ n_eff T_n (block Toeplitz),
        # sigma^2 ~ V n_eff / (n_eff - m n)
        blocks = [[R[j - i] if j >= i else R[i - j].T for j in range(n)] for i in range(n)]
        T = np.block(blocks)
        return loss[n - 1] / (n_eff - mc * n) * np.linalg.inv(T)

    return _Fits(theta=theta, loss=np.clip(data_loss, 0.0, None), n_equations=M,
                 sample_range=(t0, N - 1), solver="levinson", covariance=covariance,
                 rank_deficient=unreliable, recursion_loss=np.clip(loss, 0.0, None))


def _still_positive(Pf: np.ndarray, Pb: np.ndarray, Pf_old: np.ndarray, R0: np.ndarray) -> bool:
    """The recursion's health: both error covariances positive definite and the loss not rising."""
    d = np.sqrt(np.diag(R0))
    for P in (Pf, Pb):
        Ps = 0.5 * (P + P.T) / d[:, None] / d[None, :]
        if not np.all(np.isfinite(Ps)) or np.linalg.eigvalsh(Ps)[0] <= 1e-15:
            return False
    return bool(Pf[0, 0] <= Pf_old[0, 0] * (1 + 1e-9))


def _exact_gram(y: np.ndarray, U: np.ndarray, n_max: int, delays: tuple) -> np.ndarray:
    """Exact ``[Phi y]^T [Phi y]`` on the common range from correlation sums plus end corrections.

    Block ``G(j, k) = sum_{t=t0}^{N-1} x(t-j) x(t-k)^T`` (j, k = 0..n_max). The first block row is the
    full-range lagged sum minus the head terms; the others follow along each diagonal from
    ``G(j+1, k+1) = G(j, k) + x(t0-j-1) x(t0-k-1)^T - x(N-1-j) x(N-1-k)^T``. Returns the augmented
    matrix in the order ``[phi_{n_max}(t), y(t)]``.
    """
    U, delays = _as_inputs(U, delays)
    X, _ = _channels(y, U, delays, pad_last=True)
    L = X.shape[1]  # sample s of X is time s + s_off; the common range starts at s = n_max
    K = n_max
    mc = X.shape[0]
    C = lagged_products(X, K)
    G = np.empty((K + 1, K + 1, mc, mc))
    for lag in range(K + 1):
        head = X[:, lag:K] @ X[:, : K - lag].T  # terms s = lag..K-1, before the common range
        G[0, lag] = C[:, :, lag] - head
        i = np.arange(K - lag)  # corrections for j = 1..K-lag
        sh = K - 1 - i
        st = L - 1 - i
        d = np.einsum("pi,qi->ipq", X[:, sh], X[:, sh - lag])
        d -= np.einsum("pi,qi->ipq", X[:, st], X[:, st - lag])
        diag = G[0, lag][None] + np.cumsum(d, axis=0)
        j = np.arange(1, K - lag + 1)
        G[j, j + lag] = diag
    full = np.empty((mc * (K + 1), mc * (K + 1)))
    for j in range(K + 1):
        for k in range(j, K + 1):
            full[mc * j : mc * j + mc, mc * k : mc * k + mc] = G[j, k]
            full[mc * k : mc * k + mc, mc * j : mc * j + mc] = G[j, k].T
    idx = np.r_[mc : mc * (K + 1), 0]  # regressor blocks x(t-1..t-K), then the target y(t)
    return full[np.ix_(idx, idx)]


def _regressor(y: np.ndarray, U: np.ndarray, n_max: int, delays: tuple, t0: int) -> np.ndarray:
    """``[Phi_{n_max}, y]`` on rows ``t0..N-1`` (interleaved columns), for the QR path and the tests.

    Returned in Fortran order (what the Householder QR works on): row ``t`` is
    ``[x(t-1), .., x(t-n_max), y(t)]`` with ``x = [y, v_1, .., v_k]`` (see :func:`_channels`); each
    channel's ``n_max`` delayed columns are one copy from a view of its sliding windows.
    """
    U, delays = _as_inputs(U, delays)
    X, s_off = _channels(y, U, delays, pad_last=True)
    return _lagged_columns(X, n_max, t0 - s_off)


def _lagged_columns(X: np.ndarray, n_max: int, s0: int) -> np.ndarray:
    """:func:`_regressor` from the channels ``X`` (:func:`_channels`), ``s0`` the channel sample of row 0."""
    mc, L = X.shape
    M, p = L - s0, mc * n_max
    Z = np.empty((M, p + 1), order="F")
    step = X.strides[1]
    for c in range(mc):
        # columns c, c + mc, ..: channel c delayed by 1..n_max, one copy from a read-only view of its
        # sliding windows (window i holds x_c(s0 - n_max + i .. s0 - 1 + i), the last sample it reaches is
        # x_c(L - 2); reversed, lags 1..n_max of row i). np.lib.stride_tricks.sliding_window_view makes the
        # same view with ~25 us of argument handling per call.
        windows = np.lib.stride_tricks.as_strided(X[c, s0 - n_max :], shape=(M, n_max), strides=(step, step),
                                                  writeable=False)
        Z[:, c:p:mc] = windows[:, ::-1]
    Z[:, p] = X[0, s0:]
    return Z


@functools.lru_cache(maxsize=16)
def _gram_layout(n_max: int, mc: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Where the window sums ``W[c, c2, j, k]`` of :func:`_regressor_gram` go in ``Z^T Z``.

    ``W[c, c2, j, k]`` is the product of the columns ``x_c(s - j)`` and ``x_c2(s - j - k)``
    (``j + k <= n_max``); ``Z`` holds ``x_c(s - j)`` for ``j = 1..n_max`` (column ``(j - 1) mc + c``) and
    ``y(s) = x_0(s)`` (the last column). Returns the flat indices into ``W`` and the row and column in
    ``Z^T Z`` of each entry.
    """
    column = np.full((n_max + 1, mc), -1)  # Z's column of x_c(s - j); -1: not a column of Z
    column[1:] = np.arange(mc * n_max).reshape(n_max, mc)
    column[0, 0] = mc * n_max
    c, c2, j, k = np.meshgrid(np.arange(mc), np.arange(mc), np.arange(n_max + 1), np.arange(n_max + 1),
                              indexing="ij")
    rows, cols = column[j, c], column[np.minimum(j + k, n_max), c2]
    keep = (j + k <= n_max) & (rows >= 0) & (cols >= 0)
    src = np.ravel_multi_index((c[keep], c2[keep], j[keep], k[keep]), c.shape)
    return src, rows[keep], cols[keep]


def _regressor_gram(X: np.ndarray, n_max: int, s0: int) -> np.ndarray:
    """``Z^T Z`` of ``Z = _lagged_columns(X, n_max, s0)`` from the channels' lagged sums, without ``Z``.

    The product of the columns ``x_c(s - j)`` and ``x_c2(s - j - k)`` over the rows ``s = s0..L-1`` is the
    full-range lagged sum ``sum_r x_c(r) x_c2(r - k)`` minus its terms before ``r = s0 - j`` and after
    ``r = L - 1 - j`` (at most ``n_max`` each): ``(1 + k)^2`` lagged sums of ``n_max + 1`` lags and two small
    cumulative sums, instead of a GEMM of ``Z`` with itself (about 3x faster at 10^4 x 41). The entries
    equal the GEMM's up to rounding (the order of the sums differs).
    """
    n = n_max
    X = X[:, s0 - n :]  # the samples the rows reach: rows from s = n on
    mc, L = X.shape
    full = np.empty((mc, mc, n + 1))  # full[c, c2, k] = sum_{r=k}^{L-1} x_c(r) x_c2(r - k)
    for c in range(mc):
        for c2 in range(mc):
            full[c, c2] = lagged_dot(X[c], X[c2], n)
    r, k = np.arange(n)[:, None], np.arange(n + 1)[None, :]
    # head: x_c(r) x_c2(r - k) for r = 0..n-1 (zero for r < k); the rows of block j leave out r < n - j
    early = np.concatenate((np.zeros((mc, n)), X[:, :n]), axis=1)[:, n + r - k]  # x(r - k), zero before 0
    head = np.zeros((mc, mc, n + 2, n + 1))
    np.cumsum(X[:, None, :n, None] * early[None], axis=2, out=head[:, :, 1 : n + 1])
    # tail: x_c(L-1-i) x_c2(L-1-i-k) for i = 0..n-1; the rows of block j leave out i < j
    late = X[:, ::-1][:, : 2 * n]  # late[:, i] = x(L - 1 - i)
    tail = np.zeros((mc, mc, n + 1, n + 1))
    np.cumsum(late[:, None, :n, None] * late[None, :, r + k], axis=2, out=tail[:, :, 1:])
    window = full[:, :, None, :] - head[:, :, n::-1] - tail  # head[:, :, n - j]: the sum over r < n - j
    src, rows, cols = _gram_layout(n, mc)
    values = window.ravel()[src]
    G = np.empty((mc * n + 1, mc * n + 1))
    G[rows, cols] = values
    G[cols, rows] = values
    return G


def _regressor_r(y: np.ndarray, U: np.ndarray, n_max: int, delays: tuple, t0: int,
                 cholesky: bool = True) -> tuple[np.ndarray, str]:
    """The ``(c, c)`` upper-triangular factor ``R`` of ``Z = [Phi_{n_max}, y]`` (``Z = Q R``), and how.

    CholeskyQR2 ("cholesky-qr2") with matrix-matrix BLAS, about 1.5x faster than the Householder QR at
    10^4 x 41 (docs/throughput.md): ``G = Z^T Z`` (from the channels' lagged sums, :func:`_regressor_gram`);
    ``R1`` the Cholesky factor of ``G`` equilibrated to a unit diagonal, columns scaled back;
    ``Q1 = Z R1^-1`` (TRSM, in place); ``R2`` the Cholesky factor of ``Q1^T Q1`` (GEMM); ``R = R2 R1``. The
    second pass makes ``Q = Q1 R2^-1`` orthogonal to rounding, so ``R`` is as accurate as Householder's
    whenever the first factor is conditioned well enough (``_CHOLQR2_MAX_COND``): ``R1`` only needs to make
    ``Q1`` well conditioned, so how ``G`` was summed does not matter beyond rounding. Otherwise (a Cholesky
    factor that fails, an estimate above the limit, a non-finite value: near-collinear regressors, a
    noise-free record whose ``y`` lies in their span) the Householder QR of ``Z`` ("qr"); ``cholesky=False``
    asks for that one directly (tests, bench).
    """
    U, delays = _as_inputs(U, delays)
    X, s_off = _channels(y, U, delays, pad_last=True)
    s0 = t0 - s_off  # channel sample of the first row
    Z = _lagged_columns(X, n_max, s0)
    if not cholesky:
        return _householder_r(Z), "qr"
    G = _regressor_gram(X, n_max, s0)
    d = np.sqrt(np.diag(G))
    if np.all(np.isfinite(G)) and np.all(d > 0):
        R1, info = lapack.dpotrf(G / d[:, None] / d[None, :], lower=0, clean=1)
        rcond = lapack.dtrcon(R1)[0] if info == 0 else 0.0
        if rcond * _CHOLQR2_MAX_COND >= 1.0:
            R1 *= d[None, :]  # R1^T R1 = G
            Q1 = blas.dtrsm(1.0, R1, Z, side=1, lower=0, overwrite_b=1)  # Z R1^-1, Z's storage
            R2, info = lapack.dpotrf(Q1.T @ Q1, lower=0, clean=1)
            if info == 0:
                R = R2 @ R1
                if np.all(np.isfinite(R)):
                    return R, "cholesky-qr2"
            Z = _lagged_columns(X, n_max, s0)  # overwritten by Q1: built again
    return _householder_r(Z), "qr"


def _householder_r(Z: np.ndarray) -> np.ndarray:
    """The ``(c, c)`` upper-triangular factor of a Householder QR of the ``M x c`` matrix ``Z`` (M >= c).

    LAPACK's ``geqrt`` (compact-WY blocks of ``_QR_BLOCK`` columns): the same reflections as ``geqrf``
    (``scipy.linalg.qr``), about twice as fast on a tall matrix of a few dozen columns. ``Z`` is
    overwritten when it is a Fortran-ordered float array.
    """
    c = Z.shape[1]
    qr, _, info = lapack.dgeqrt(min(_QR_BLOCK, c), Z, overwrite_a=1)
    if info != 0:
        raise np.linalg.LinAlgError(f"geqrt failed (info {info})")
    return np.triu(qr[:c])


def _solve_upper(R: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``R^-1 b`` for an upper-triangular ``R`` (LAPACK ``trtrs``, as ``scipy.linalg.solve_triangular``)."""
    x, info = lapack.dtrtrs(R, b)
    if info > 0:
        raise np.linalg.LinAlgError(f"singular triangular factor (pivot {info})")
    return x


def _r_factor_from_gram(Ga: np.ndarray) -> np.ndarray:
    """Upper-triangular ``R`` with ``R^T R = Ga`` (equilibrated Cholesky; eigen square root if not PD)."""
    s = np.sqrt(np.diag(Ga))
    s[s == 0] = 1.0
    Gs = Ga / s[:, None] / s[None, :]
    try:
        Rs = scipy.linalg.cholesky(Gs, lower=False, check_finite=False)
        if not np.all(np.isfinite(Rs)):
            raise np.linalg.LinAlgError
    except np.linalg.LinAlgError:
        w, V = np.linalg.eigh(Gs)
        S = np.sqrt(np.clip(w, 0.0, None))[:, None] * V.T
        Rs = np.linalg.qr(S, mode="r")
    return Rs * s[None, :]


def _exact_fits(y: np.ndarray, U: np.ndarray, n_max: int, delays: tuple, solver: str = "auto") -> _Fits:
    """Exact nested least squares of orders 1..n_max on one common range, from one triangular factor.

    ``solver``: ``"auto"`` (by size), ``"qr"`` (factor the regressor: CholeskyQR2, Householder when
    ill-conditioned), ``"householder"`` (that fallback alone) or ``"gram"`` (correlation sums).
    """
    U, delays = _as_inputs(U, delays)
    N = y.size
    mc = 1 + U.shape[0]
    t0 = n_max + max(max(d - 1 for d in delays), 0)
    M = N - t0
    p = mc * n_max
    work = M * (p + 1) ** 2
    if solver == "auto":
        solver = "qr" if work <= _QR_WORK_LIMIT else "gram"
    if solver == "gram":
        Ga = _exact_gram(y, U, n_max, delays)
        col_norm = np.sqrt(np.clip(np.diag(Ga), 0.0, None))
        R = _r_factor_from_gram(Ga)
        solver_name = "gram-cholesky"
        rel = np.abs(np.diag(R))[:p] / np.where(col_norm[:p] > 0, col_norm[:p], 1.0)
        if rel.min() < _GRAM_ILL_CONDITIONED and work <= _QR_FALLBACK_LIMIT:
            # The Gram route squares the condition number: on ill-conditioned records (near-dependent
            # regressor columns) it would lose the digits that QR keeps, so pay for the QR.
            solver = "qr"
    if solver in ("qr", "householder"):
        R, solver_name = _regressor_r(y, U, n_max, delays, t0, cholesky=solver == "qr")
        col_norm = np.sqrt(np.einsum("ij,ij->j", R, R))  # Q is orthogonal: the columns' norms of Phi
    elif solver != "gram":
        raise ValueError(f"unknown solver {solver!r}")
    tol = _RANK_TOL["gram" if solver == "gram" else "qr"]
    piv = np.abs(np.diag(R))[:p]
    dependent = piv <= tol * np.where(col_norm[:p] > 0, col_norm[:p], 1.0)
    first_bad = int(np.argmax(dependent)) if dependent.any() else p
    z = R[:, p]
    tail = np.cumsum((z**2)[::-1])[::-1]  # tail[i] = sum_{j >= i} z_j^2
    theta: list[np.ndarray] = []
    loss = np.empty(n_max)
    deficient = []
    for n in range(1, n_max + 1):
        k = mc * n
        if k <= first_bad:
            th = _solve_upper(R[:k, :k], z[:k])
            sse = tail[k]
        else:
            deficient.append(n)
            th = scipy.linalg.lstsq(R[:k, :k], z[:k], cond=tol, check_finite=False)[0]
            sse = float(np.sum((z[:k] - R[:k, :k] @ th) ** 2) + tail[k])
        theta.append(th)
        loss[n - 1] = sse / M

    def covariance(n: int) -> np.ndarray:
        k = mc * n
        sigma2 = loss[n - 1] * M / (M - k)
        Rinv = scipy.linalg.pinv(R[:k, :k]) if n in deficient else scipy.linalg.solve_triangular(
            R[:k, :k], np.eye(k), check_finite=False)
        return sigma2 * (Rinv @ Rinv.T)

    return _Fits(theta=theta, loss=loss, n_equations=M, sample_range=(t0, N - 1), solver=solver_name,
                 covariance=covariance, rank_deficient=tuple(deficient))


def _fit_all_orders(y: np.ndarray, u: np.ndarray, n_max: int, delay, method: str) -> _Fits:
    """Parameters and losses of every order 1..n_max (the sweep without selection or diagnostics).

    ``u`` is ``(N,)`` or ``(k, N)`` (one row per input), ``delay`` an int or one per input.
    """
    U, delays = _as_inputs(u, delay)
    if method == "levinson":
        return _levinson_fits(y, U, n_max, delays)
    return _exact_fits(y, U, n_max, delays)


# ==================================================================================================
# criteria and selection
def _criteria(loss: np.ndarray, orders: np.ndarray, M: int, extra: int = 0, per_order: int = 2) -> dict:
    """FPE/AIC/BIC/F-test over ``orders``: ``per_order`` parameters per order (``1 + inputs``) plus
    ``extra`` (FMLS: ``m``)."""
    p = per_order * orders.astype(float) + extra
    with np.errstate(divide="ignore", invalid="ignore"):
        logv = np.log(loss)
        fpe = loss * (M + p) / (M - p)
        aic = M * logv + 2 * p
        bic = M * logv + p * np.log(M)
        ftest = np.full(orders.size, np.nan)
        v0, v1 = loss[:-1], loss[1:]
        df1 = float(per_order) * np.diff(orders).astype(float)
        df2 = M - float(per_order) * orders[1:].astype(float) - extra
        F = np.maximum(v0 - v1, 0.0) / df1 / (np.where(v1 > 0, v1, 1.0) / np.where(df2 > 0, df2, 1.0))
        p_values = scipy.special.fdtrc(df1, np.where(df2 > 0, df2, 1.0), F)  # scipy.stats.f.sf, vectorised
        p_values = np.where(v1 <= 0, np.where(v0 > 0, 0.0, 1.0), p_values)
        ftest[:-1] = np.where(df2 > 0, p_values, np.nan)
    return {"aic": aic, "fpe": fpe, "bic": bic, "ftest_p": ftest}


def _select(criteria: dict, orders: np.ndarray, criterion: str, alpha: float) -> int:
    if criterion == "ftest":
        p = criteria["ftest_p"]
        for i in range(orders.size - 1):
            if not p[i] < alpha:  # NaN (no test possible) counts as not significant
                return int(orders[i])
        return int(orders[-1])
    values = np.where(np.isnan(criteria[criterion]), np.inf, criteria[criterion])
    return int(orders[int(np.argmin(values))])


# ==================================================================================================
# validation
def _check_options(dt, min_order, max_order, method, criterion, alpha, detrend, lags) -> tuple:
    choice("method", method, METHODS)
    choice("criterion", criterion, CRITERIA)
    choice("detrend", detrend, DETRENDS)
    min_order = integer("min_order", min_order, minimum=1)
    max_order = integer("max_order", max_order, minimum=1, maximum=MAX_ORDER_LIMIT)
    if min_order > max_order:
        raise ValueError(f"min_order ({min_order}) must not exceed max_order ({max_order})")
    lags = integer("lags", lags, minimum=1)
    dt = number("dt", dt, minimum=0, open_low=True)
    alpha = number("alpha", alpha, minimum=0, maximum=1, open_low=True, open_high=True)
    return dt, min_order, max_order, alpha, lags


def _check_delay(delay, n_inputs: int) -> tuple[int, ...] | str:
    """``delay`` as one int per input, or ``"auto"``."""
    if isinstance(delay, str):
        if delay != "auto":
            raise ValueError(f"delay must be a number of samples, one per input, or 'auto'; got {delay!r}")
        return "auto"
    if np.ndim(delay) == 0:
        return (integer("delay", delay, minimum=0),) * n_inputs
    ds = [integer("delay", d, minimum=0) for d in list(delay)]
    if len(ds) != n_inputs:
        raise ValueError(f"delay has {len(ds)} entries for {n_inputs} input(s)")
    return tuple(ds)


def required_samples(max_order: int, delay=1, noise_order: int = 0, n_inputs: int = 1) -> int:
    """Shortest record the sweep accepts: start-up plus two equations per parameter (plus one).

    Parameters
    ----------
    max_order : int
        Largest order of the sweep.
    delay : int or sequence of int
        Input delay(s) in samples (``"auto"`` counts as the largest candidate, ``AUTO_MAX_DELAY``).
    noise_order : int
        ``m`` of ``estimator="fmls"`` (0 for least squares): the auxiliary model has order
        ``p = max_order + m``.
    n_inputs : int
        Number of inputs (each adds ``max_order`` parameters).

    Returns
    -------
    int
        One input: ``p + max(delay - 1, 0)`` samples of start-up plus ``4 p + 1`` equations,
        ``p = max_order + m`` (:func:`sysid.fmls.required_samples` for the largest order); ``k`` inputs:
        ``p + max(d_i - 1, 0)`` plus ``2 (1 + k) p + 1``.
    """
    if isinstance(delay, str):
        delay = AUTO_MAX_DELAY
    d = int(np.max(delay))
    if n_inputs == 1:
        return fmls_required_samples(max_order, noise_order, d)
    p = max_order + noise_order  # the auxiliary order under fmls (noise_order 0 for least squares)
    return p + max(d - 1, 0) + 2 * (1 + n_inputs) * p + 1


def _check_signals(u, y, max_order: int, delays: tuple, noise_order: int = 0) -> tuple[np.ndarray, ...]:
    if np.ndim(u) == 2:
        y = signal("y", y)
        if np.shape(u)[0] != y.size:
            raise ValueError(f"u must have as many samples as y ({y.size}); got {np.shape(u)[0]}")
        U = signal_2d("u", u, y.size)
    else:
        u1, y = siso_record(u, y)
        U = u1[:, None]
    for name, a in (("u", U), ("y", y)):
        big = float(np.max(np.abs(a)))
        if big > _MAX_ABS_VALUE:
            raise ValueError(
                f"channel {name} has values up to {big:.3g}: rescale the record "
                f"(|values| <= {_MAX_ABS_VALUE:g}), its squares would overflow"
            )
    need = required_samples(max_order, delays, noise_order, U.shape[1])
    if y.size < need:
        with_m = f" and noise_order={noise_order}" if noise_order else ""
        dl = delays[0] if len(set(delays)) == 1 else list(delays)
        raise ValueError(
            f"the record is too short: {y.size} samples, but max_order={max_order} with delay={dl}"
            f"{with_m} needs at least {need} samples; lower max_order or supply a longer record"
        )
    U = varying("u", U) if U.shape[1] > 1 else varying("u", U[:, 0])[:, None]
    return U, varying("y", y)


def _detrend(x: np.ndarray, how: str) -> np.ndarray:
    """``x`` (``(N,)`` or ``(N, k)``, along axis 0) with its mean, linear trend or nothing removed."""
    if how == "mean":
        return x - x.mean(axis=0)
    if how == "linear":
        return scipy.signal.detrend(x, type="linear", axis=0)
    return x.copy()


def _validation_losses(models: list[ArxModel], validation, n_inputs: int) -> np.ndarray:
    """Mean squared one-step error of every model on the validation record (record units)."""
    u_val, y_val = validation
    y_val = signal("validation y", y_val)
    u_val = signal_2d("validation u", u_val, y_val.size)
    if u_val.shape[1] != n_inputs:
        raise ValueError(f"the validation record has {u_val.shape[1]} input(s), the estimation {n_inputs}")
    u_arg = u_val[:, 0] if n_inputs == 1 else u_val
    out = []
    for mod in models:
        if y_val.size <= mod.initial_samples + 1:
            raise ValueError(f"the validation record is too short ({y_val.size} samples) for order "
                             f"{mod.order}")
        with np.errstate(over="ignore", invalid="ignore"):
            e = mod.one_step_residuals(u_arg, y_val)
            out.append(float(np.mean(e**2)))
    return np.array(out)


def _delay_hints(fit: ArxFit, names: list[str]) -> list[str]:
    """Warnings for inputs whose ``b`` starts with coefficients zero within two standard errors."""
    notes = []
    se_rows = np.reshape(fit.std_errors["b"], fit.b_rows.shape)
    for i, (b, se, d) in enumerate(zip(fit.b_rows, se_rows, fit.delays, strict=True)):
        if not np.all(np.isfinite(se)) or b.size < 2:
            continue
        small = np.abs(b) <= 2.0 * se
        lead = int(np.argmin(small)) if not small.all() else 0
        if lead >= 1:
            notes.append(f"the first {lead} coefficient(s) of B for input {names[i]} are zero within two "
                         f"standard errors: the input delay is likely {d + lead} samples, not {d} (set "
                         f"delay={d + lead} or delay='auto')")
    return notes


# ==================================================================================================
def order_sweep(
    u: ArrayLike,
    y: ArrayLike,
    *,
    dt: float = 1.0,
    min_order: int = 1,
    max_order: int = 10,
    delay: int | list | str = 1,
    method: str = "exact",
    criterion: str = "bic",
    alpha: float = 0.01,
    detrend: str = "mean",
    lags: int = 25,
    estimator: str = "ls",
    noise_order: int = 1,
    validation: tuple | None = None,
    progress: Callable[[float, str], None] | None = None,
) -> OrderSweepResult:
    """Fit ARX models of every order ``min_order..max_order`` and select one (paper 000).

    Parameters
    ----------
    u : array_like, shape (N,) or (N, n_inputs)
        Input record(s), uniformly sampled (several inputs: multi-input single-output ARX, every ``B_i``
        with ``n`` coefficients).
    y : array_like, shape (N,)
        Output record.
    dt : float
        Sample time in s (sets the modes' Hz and the frequency grid).
    min_order, max_order : int
        Orders ``n`` of ``A`` (each ``B_i`` has ``n`` coefficients); ``1 <= min_order <= max_order <= 100``.
    delay : int, sequence of int, or "auto"
        Input delay ``nk >= 0`` in samples (one for all inputs or one per input): ``y(t)`` depends on
        ``u(t-nk), ..., u(t-nk-n+1)``. ``"auto"`` estimates it first (:func:`sysid.delay.estimate_delay`,
        MATLAB's ``delayest`` rule, candidates ``0..AUTO_MAX_DELAY``); the result's ``delay_estimate`` says
        what was found.
    method : {"exact", "levinson"}
        ``"exact"`` (default): exact least squares of all orders on a common sample range (the loss per
        order is numpy's lstsq's to rounding). ``"levinson"``: windowed correlations and the block-Levinson
        order recursion (paper 000; for long records). See the module notes.
    criterion : {"bic", "aic", "fpe", "ftest", "validation"}
        Order-selection rule; ``"validation"`` picks the smallest one-step loss on ``validation``.
    alpha : float
        Significance level of the F-test rule and of the residual tests (``0 < alpha < 1``).
    detrend : {"mean", "linear", "none"}
        What is removed from ``u`` and ``y`` before fitting. The models carry the removed means as their
        operating point (``u_offset``, ``y_offset``), so they simulate and predict in record units.
    lags : int
        Lags of the residual whiteness (Ljung-Box) and residual/input tests.
    estimator : {"ls", "fmls"}
        ``"ls"``: least squares (``method``). ``"fmls"``: fast multi-step least squares (paper 001,
        :func:`sysid.fmls`), consistent under coloured noise ``A y = B u + e / C``: every order is fitted
        with an AR noise model ``C`` of order ``noise_order`` on one common sample range, and its loss is
        the minimum of the *white* one-step error ``mean (C (A y - B u))^2`` (``refine="pem"``, started
        from the paper's one-pass estimate, which each model keeps as ``one_pass``, and from least
        squares), so it never exceeds the LS loss of the same order on the same rows and the criteria
        compare like with like (``method`` is not used; the criteria count ``n (k + 1) + m``
        parameters; standard errors are the Gauss-Newton ones of ``a, b, C`` jointly; several inputs
        are accepted; docs/fmls.md).
    noise_order : int
        ``m >= 0``, the order of ``C`` under ``estimator="fmls"`` (ignored under ``"ls"``).
    validation : (u_val, y_val), optional
        A validation record in the same units and channels: each order's one-step loss on it is
        ``criteria["validation"]`` (required by ``criterion="validation"``).
    progress : callable, optional
        ``progress(fraction, stage)`` at each stage (fitting the orders, selecting, diagnostics); an
        exception it raises (e.g. a cancel) stops the sweep.

    Returns
    -------
    OrderSweepResult

    Raises
    ------
    ValueError
        For inputs that cannot work: lengths differ, NaN/Inf, a record too short for ``max_order`` (the
        message says how many samples are needed), a constant input or output, or a bad option.
    """
    dt, min_order, max_order, alpha, lags = _check_options(
        dt, min_order, max_order, method, criterion, alpha, detrend, lags
    )
    estimator = choice("estimator", estimator, ESTIMATORS)
    n_inputs = int(np.shape(u)[1]) if np.ndim(u) == 2 else 1
    delays = _check_delay(delay, n_inputs)
    if criterion == "validation" and validation is None:
        raise ValueError("criterion='validation' needs a validation record (validation=(u_val, y_val))")
    m = integer("noise_order", noise_order, minimum=0) if estimator == "fmls" else 0
    delay_estimate = None
    if delays == "auto":
        U0, y0 = _check_signals(u, y, max_order, (AUTO_MAX_DELAY,) * n_inputs, m)
        delay_estimate = estimate_delay(U0, y0, max_delay=AUTO_MAX_DELAY)
        delays = delay_estimate.delays
    U, y = _check_signals(u, y, max_order, delays, m)
    Ud = _detrend(U, detrend)
    yd = _detrend(y, detrend)
    names = ["u"] if n_inputs == 1 else [f"u{i}" for i in range(n_inputs)]
    for i in range(n_inputs):
        if not np.any(Ud[:, i]):
            raise ValueError(f"input {names[i]} is zero after detrend={detrend!r}: it does not excite the "
                             "system")
    if not np.any(yd):
        raise ValueError(f"output y is zero after detrend={detrend!r}: there is no response to identify")
    # the operating point the models carry (the removed means; under "linear" the means, the trend is not
    # part of the model)
    u_off = U.mean(axis=0) if detrend != "none" else np.zeros(n_inputs)
    y_off = float(y.mean()) if detrend != "none" else 0.0
    offsets = (float(u_off[0]) if n_inputs == 1 else u_off, y_off)
    delay_arg = delays[0] if n_inputs == 1 else delays

    # Fit in units of each channel's RMS (any record scale works), then map back:
    # y = s_y y~, u_i = s_i u_i~  =>  a unchanged, b_i = b_i~ s_y / s_i, loss = loss~ s_y^2.
    s_u = np.array([rms_scale(Ud[:, i]) for i in range(n_inputs)])
    s_y = rms_scale(yd)
    Us, ys = (Ud / s_u).T, yd / s_y  # Us: (k, N)
    report = progress or (lambda fraction, stage: None)
    report(0.1, f"fitting orders 1..{max_order} ({estimator})")
    fmls_models = None
    if estimator == "fmls":
        fmls_models, fits = _fmls_fits(Us, ys, max_order, m, delays, dt)
    else:
        fits = _fit_all_orders(ys, Us, max_order, delays, method)
    mc = 1 + n_inputs
    gain = np.tile(np.r_[1.0, s_y / s_u], max_order)
    orders = np.arange(min_order, max_order + 1)
    all_loss = fits.loss * s_y**2
    loss = all_loss[orders - 1]
    # a loss at the rounding level is no fit difference: the criteria see at least the floor, so on a
    # noise-free record the smallest order that fits it exactly wins (not whichever rounds lowest)
    floor = LOSS_ROUNDING_FLOOR * s_y**2
    report(0.6, f"selecting the order ({criterion})")
    criteria = _criteria(np.maximum(loss, floor), orders, fits.n_equations, extra=m, per_order=mc)
    if fmls_models is not None:  # keep the noise model C (and the white residual definition)
        models = [_rescale_fmls(fmls_models[n - 1], s_u[0] if n_inputs == 1 else s_u, s_y, offsets)
                  for n in orders]
    else:
        models = [_theta_to_model(fits.theta[n - 1] * gain[: mc * n], int(n), delay_arg, all_loss[n - 1], dt,
                                  n_inputs, offsets) for n in orders]
    if validation is not None:
        criteria["validation"] = _validation_losses(models, validation, n_inputs)
    selected = _select(criteria, orders, criterion, alpha)

    chosen = models[selected - min_order]
    g_sel = gain[: mc * selected]
    cov = fits.covariance(selected) * g_sel[:, None] * g_sel[None, :]
    se = np.sqrt(np.clip(np.diag(cov), 0.0, None)).reshape(selected, mc)
    report(0.7, f"diagnostics of order {selected}")
    # diagnostics (computed on first use, in RMS units inside ArxFit) on the detrended record about the
    # operating point, with the model's own residual definition (FMLS: the white C (A y - B u))
    fit = scaled_fit(chosen, Us, ys, s_u, s_y, lags=lags, alpha=alpha,
                     std_errors={"a": se[:, 0], "b": se[:, 1] if n_inputs == 1 else se[:, 1:].T},
                     covariance=_ab_covariance(cov, selected, n_inputs))
    deficient = tuple(n for n in fits.rank_deficient if min_order <= n <= max_order)
    notes = []
    noise_free = bool(loss[selected - min_order] <= floor)
    if noise_free:
        notes.append(f"the record looks noise-free: order {selected} fits it to rounding (loss "
                     f"{loss[selected - min_order]:.3g}), and higher orders cannot fit it better")
    if selected == max_order and max_order > min_order:
        notes.append(f"the selected order is max_order={max_order}: the {criterion} criterion may still "
                     "improve at higher orders (raise max_order, or suspect coloured noise)")
    if deficient and method == "exact":
        notes.append(f"orders {', '.join(map(str, deficient))} have a singular regressor (input not "
                     "persistently exciting, or noise-free data): solved as minimum-norm least squares")
    elif deficient:
        notes.append(f"levinson: the order recursion broke down beyond order {deficient[0] - 1} (rounding, "
                     f"or the windowing bias of an ill-conditioned record); orders {deficient[0]}.."
                     f"{deficient[-1]} repeat that order. Use method='exact'")
    if fits.recursion_loss is not None:
        # a-posteriori check of the recursion: its windowed loss against the loss on the data itself
        j = fits.recursion_loss[selected - 1] * s_y**2
        if not 0.5 * chosen.loss <= j <= 2.0 * chosen.loss:
            notes.append(f"levinson: the selected model's one-step loss on the data ({chosen.loss:.4g}) "
                         f"differs from the recursion's ({j:.4g}); the record is too short or too "
                         "ill-conditioned for the windowed estimate. Use method='exact'")
    if fmls_models is not None:
        notes.extend(fmls_sweep_notes(models, chosen))
    if not fit.is_stable:
        notes.append("the selected model is unstable (a pole on or outside the unit circle): its free-run "
                     "simulation and fit are not meaningful")
    if not noise_free and estimator == "ls":
        notes.extend(_delay_hints(fit, names))
    return OrderSweepResult(
        orders=orders,
        loss=loss,
        criteria=criteria,
        selected_order=selected,
        criterion=criterion,
        method=method,
        detrend=detrend,
        n_samples=int(y.size),
        dt=dt,
        delay=delay_arg,
        alpha=alpha,
        n_equations=int(fits.n_equations),
        sample_range=tuple(int(s) for s in fits.sample_range),
        solver=fits.solver,
        models=models,
        model=fit,
        rank_deficient_orders=deficient,
        notes=tuple(notes),
        noise_free=noise_free,
        estimator=estimator,
        noise_order=m if estimator == "fmls" else None,
        delay_estimate=delay_estimate,
    )


def _fmls_fits(
    Us: np.ndarray, ys: np.ndarray, n_max: int, m: int, delays: tuple, dt: float
) -> tuple[list[FmlsModel], _Fits]:
    """FMLS of orders 1..n_max on one common range (``sysid.fmls.fmls_orders``) in the ``_Fits`` shape."""
    k = Us.shape[0]
    u, d = (Us[0], delays[0]) if k == 1 else (Us.T, delays)
    models, M, srange = fmls_orders(u, ys, max_order=n_max, noise_order=m, delay=d, dt=dt)
    theta = [np.column_stack([-mod.a[1:], mod.b_rows.T]).ravel() for mod in models]  # interleaved by lag
    loss = np.array([mod.loss for mod in models])

    def covariance(n: int) -> np.ndarray:
        # the Gauss-Newton covariance of the white-loss minimiser (a, b and C jointly), of its a, b in the
        # order and signs of theta = [-a1, b_1(0), .., b_k(0), -a2, ...]
        x_index = np.column_stack([np.arange(n)] + [n + i * n + np.arange(n) for i in range(k)]).ravel()
        sign = np.tile(np.r_[-1.0, np.ones(k)], n)
        return models[n - 1].covariance[np.ix_(x_index, x_index)] * sign[:, None] * sign[None, :]

    return models, _Fits(theta=theta, loss=loss, n_equations=M, sample_range=srange, solver="fmls",
                         covariance=covariance)


def _rescale_fmls(model: FmlsModel, s_u: float, s_y: float, offsets: tuple = (0.0, 0.0)) -> FmlsModel:
    """An FMLS model fitted in RMS units, in record units (``b``, ``F`` times ``s_y/s_u``, loss ``s_y^2``),
    around the operating point ``offsets = (u_offset, y_offset)``."""
    return dataclasses.replace(model.rescaled(s_u, s_y), u_offset=offsets[0], y_offset=offsets[1])
