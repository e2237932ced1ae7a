"""Fast multi-step least squares, FMLS (paper 001: Zhou & Tu, ~1987).

System (paper 001, eqs 1-2): ``A(q^-1) x(k) = B(q^-1) u(k)``, ``y(k) = x(k) + v(k)`` with coloured
noise ``v``; plain least squares on ``A y = B u + A v`` is biased because ``A v`` is not white.

FMLS in two stages:

1. **Auxiliary (extended) model** (eqs 3-7): a whitening filter ``C = 1 + c1 q^-1 + ... + cm q^-m``
   with ``C A v = e`` white gives ``E y = F u + e``, ``E = C A``, ``F = C B``, both of order
   ``p = m + n``. Its LS estimate ``alpha = R^-1 Q`` (eqs 8-9) is formed from correlation sums only
   (eq 10): ``R = [[R_yy, -R_uy], [-R_uy^T, R_uu]]`` is inverted blockwise (eqs 11, 13) so only the
   ``p x p`` Schur complement ``R_yy - W R_uy^T`` is inverted, with ``W = R_uy R_uu^-1``. When the input
   is a periodic binary m-sequence, ``R_uu^-1`` has the closed form of eq 12
   (``eta_2 I + eta_1 1 1^T``, eq 14) and ``W`` is built from row sums of ``R_uy`` (eqs 15-17) without a
   matrix product; otherwise ``R_uu`` is solved (Cholesky). The result's ``ruu_path`` says which ran.
2. **Reduction to order n** (eqs 18-23): ``A F = B E`` is linear in ``theta = [a1..an, b1..bn]``:
   ``G theta = g`` (eq 19); ``theta = (G^T G)^-1 G^T g`` is formed from the sums ``E_i, F_i, S_i, T_i``
   (eq 20) as ``X theta = z`` (eq 21) and solved by the block inverse of eq 23.

Correlation sums. ``window="exact"`` (default) uses the covariance-method sums over exactly the
regression's sample range ``t = t0 .. N-1``: for each lag one dot product of length ``N - t0``, and every
other matrix entry from it by O(1) end corrections along the diagonal, so ``R`` and ``Q`` equal
``Phi^T Phi / L`` and ``Phi^T y / L`` of direct MSLS to rounding (no ``N x 2p`` regressor is ever
built; the work is ``4p + 1`` dot products of length ``N``). ``window="correlation"`` uses the paper's
Toeplitz form (eq 10) with one correlation value per lag and no end corrections; it differs from MSLS by
end effects of order ``p / N``.

Delay. The paper writes ``B = b1 q^-1 + ... + bn q^-n``; with this package's convention
``B(q^-1) u(t - delay)``, ``b = [b0, ..., b_{n-1}]`` the paper's case is ``delay = 1``. Any delay ``d >= 0``
is handled by lagging the input columns by ``d``: ``F`` then holds ``p`` coefficients from lag ``d``.

Loss. The returned model's ``loss`` and ``residuals`` are the *white* one-step prediction errors of
``A y = B u + e / C``: ``eps = C (A y - B u)``, where ``C`` (order ``m``) is the AR model fitted by LS to the
equation error ``w = A y - B u``. That is the quantity an order-selection criterion may compare
across orders; the plain equation error ``w`` is coloured under this noise and over-fits.

Note: the package exports the *function* as ``sysid.fmls``; import the module's other names with
``from sysid.fmls import FmlsModel`` (``import sysid.fmls as m`` would bind the function).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import scipy.linalg
import scipy.optimize
import scipy.signal
from numba import njit

from sysid._jsonable import jsonable
from sysid._validation import choice, integer, siso_record
from sysid.arx import ArxModel

__all__ = [
    "FmlsModel",
    "detect_mseq",
    "fmls",
    "fmls_orders",
    "reduce_auxiliary",
    "required_samples",
    "sweep_notes",
]

RUU_CLOSED_FORM = "mseq_closed_form"
RUU_SOLVE = "general_solve"
RUU_DIRECT = "direct_lstsq"  # direct MSLS (sysid.baselines_ls.msls): no R_uu block at all


@dataclass(frozen=True, eq=False)
class FmlsModel(ArxModel):
    """An ARX model ``A y = B u(t - delay) + e / C`` estimated by FMLS (or direct MSLS).

    Adds to :class:`sysid.arx.ArxModel` (whose ``order, a, b, delay, loss, dt`` it keeps):

    Attributes
    ----------
    noise_order : int
        ``m``, the order of the whitening filter ``C``.
    c : ndarray
        ``[1, c1, ..., cm]``: AR noise model fitted to the equation error ``A y - B u``.
    auxiliary : ArxModel
        The auxiliary model ``E y = F u + e`` of order ``m + n`` (``a = E``, ``b = F``, its LS loss).
    residuals : ndarray
        White one-step prediction errors ``eps = C (A y - B u)`` from sample ``initial_samples`` on
        (empty when the fit was asked not to compute them).
    ruu_path : str
        ``"mseq_closed_form"`` (eq 12), ``"general_solve"``, or ``"direct_lstsq"`` (direct MSLS).
    ruu_closed_form_deviation : float
        ``max |R_uu - R_uu(ideal m-sequence)| / a^2`` when the closed form ran (0 when it is exact),
        ``nan`` otherwise.
    mseq_period, mseq_amplitude : int or None, float
        ``N_p`` and ``a`` of the m-sequence when the closed form ran.
    window : str
        ``"exact"`` (covariance-method sums over the regression's sample range) or ``"correlation"``.
    n_used : int
        Number of equations ``L = N - t0`` in the auxiliary regression.
    estimator : str
        ``"fmls"`` or ``"msls"``.
    refine_steps : int
        Prewhitened LS refinement steps applied after FMLS (0: the paper's estimate).
    refinement : str
        ``"none"`` (the paper's one-pass estimate), ``"gls"`` (``refine_steps`` prewhitened LS steps) or
        ``"pem"`` (the minimiser of the white loss, :func:`fmls` with ``refine="pem"``).
    start : str
        Under ``"pem"``: the start the minimum was reached from, ``"fmls"`` (the one-pass estimate) or
        ``"ls"`` (least squares with ``C = 1``); ``""`` otherwise.
    one_pass : FmlsModel or None
        Under ``"pem"``: the paper's one-pass FMLS estimate on the same rows (``None`` where its normal
        equations are singular and least squares is not).
    least_squares : FmlsModel or None
        Under ``"pem"``: the least-squares model of the same order with ``C = 1`` on the same rows
        (its ``loss`` is the bound the white loss never exceeds), with its ``covariance``.
    covariance : ndarray or None
        Under ``"pem"``: ``sigma^2 (J^T J)^+`` of ``x = [a1..an, b0..b_{n-1}, c1..cm]`` at the minimum.
    """

    noise_order: int = 0
    c: np.ndarray = None  # type: ignore[assignment]
    auxiliary: ArxModel | None = None
    residuals: np.ndarray = None  # type: ignore[assignment]
    ruu_path: str = RUU_SOLVE
    ruu_closed_form_deviation: float = float("nan")
    mseq_period: int | None = None
    mseq_amplitude: float = float("nan")
    window: str = "exact"
    n_used: int = 0
    estimator: str = "fmls"
    refine_steps: int = 0
    refinement: str = "none"
    start: str = ""
    one_pass: FmlsModel | None = None
    least_squares: FmlsModel | None = None
    covariance: np.ndarray | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.covariance is not None:
            cov = np.array(self.covariance, dtype=float)
            cov.flags.writeable = False
            object.__setattr__(self, "covariance", cov)
        c = np.array([1.0]) if self.c is None else np.asarray(self.c, dtype=float).copy()
        if c.ndim != 1 or c[0] != 1.0:
            raise ValueError("FmlsModel.c must be a 1-D array starting with 1: [1, c1, ..., cm]")
        r = np.zeros(0) if self.residuals is None else np.asarray(self.residuals, dtype=float)
        if r.base is not None or r.flags.writeable:  # keep an owned read-only array as it is (no copy)
            r = r.copy()
        c.flags.writeable = False
        r.flags.writeable = False
        object.__setattr__(self, "c", c)
        object.__setattr__(self, "residuals", r)
        object.__setattr__(self, "noise_order", int(self.noise_order))

    @property
    def initial_samples(self) -> int:
        """First sample at which ``eps = C (A y - B u)`` uses measured data only."""
        return super().initial_samples + (self.c.size - 1)

    @property
    def std_errors(self) -> dict | None:
        """Standard errors ``{"a", "b", "c"}`` (shaped as ``a[1:]``, ``b``, ``c[1:]``) from ``covariance``."""
        if self.covariance is None:
            return None
        se = np.sqrt(np.clip(np.diag(self.covariance), 0.0, None))
        n, k = self.order, self.n_inputs
        return {"a": se[:n], "b": se[n : n + k * n].reshape(self.b.shape), "c": se[n + k * n :]}

    @property
    def dc_gain_std_error(self) -> float | np.ndarray:
        """Standard error of ``B_i(1) / A(1)`` from ``covariance`` (delta method; ``nan`` without one);
        one per input when there are several."""
        k = self.n_inputs
        if self.covariance is None:
            return float("nan") if k == 1 else np.full(k, np.nan)
        n = self.order
        a1 = float(np.sum(self.a))
        out = np.empty(k)
        for i, bi in enumerate(np.atleast_2d(self.b)):
            grad = np.zeros(n * (k + 1))
            grad[:n] = -float(np.sum(bi)) / a1**2
            grad[n + i * n : n + (i + 1) * n] = 1.0 / a1
            cov = self.covariance[: n * (k + 1), : n * (k + 1)]
            out[i] = np.sqrt(max(grad @ cov @ grad, 0.0))
        return float(out[0]) if k == 1 else out

    def one_step_residuals(self, u: np.ndarray, y: np.ndarray) -> np.ndarray:
        """One-step prediction errors of ``A y = B u + e / C``: ``eps(t) = C(q^-1) [A y - B u](t)``.

        Parameters
        ----------
        u, y : array_like
            Input and output records of equal length ``N`` (``u`` as ``(N, k)`` for ``k`` inputs).

        Returns
        -------
        ndarray
            ``eps(t)`` for ``t = initial_samples, ..., N - 1``.
        """
        w = self._equation_error(u, y)
        return scipy.signal.lfilter(self.c, [1.0], w)[self.initial_samples :]

    def rescaled(self, s_u: float, s_y: float) -> FmlsModel:
        """This model fitted to ``u / s_u``, ``y / s_y``, in the units of ``u`` and ``y``.

        Parameters
        ----------
        s_u, s_y : float
            The scales the record was divided by (``s_u`` one per input for several).

        Returns
        -------
        FmlsModel
            ``b``, ``F`` times ``s_y / s_u``, losses and residuals in ``y``'s units, the covariance's ``b``
            rows and columns scaled alike; the one-pass and least-squares references likewise.
        """
        g = s_y / np.asarray(s_u, dtype=float)  # one per input
        gb = g if self.b.ndim == 1 else np.reshape(g, (-1, 1))
        aux = self.auxiliary
        aux = None if aux is None else dataclasses.replace(aux, b=aux.b * gb, loss=aux.loss * s_y**2)
        cov = self.covariance
        if cov is not None:
            n = self.order
            w = np.ones(cov.shape[0])
            w[n : n + self.b.size] = np.broadcast_to(gb, self.b.shape).ravel()
            cov = cov * w[:, None] * w[None, :]
        return dataclasses.replace(
            self,
            b=self.b * gb,
            loss=self.loss * s_y**2,
            auxiliary=aux,
            residuals=self.residuals * s_y,
            covariance=cov,
            one_pass=None if self.one_pass is None else self.one_pass.rescaled(s_u, s_y),
            least_squares=None if self.least_squares is None else self.least_squares.rescaled(s_u, s_y),
        )

    def to_dict(self) -> dict:
        """JSON-ready summary: the ARX fields plus noise model, auxiliary model and which path ran."""
        d = super().to_dict()
        d.update(
            jsonable(
                {
                    "estimator": self.estimator,
                    "noise_order": self.noise_order,
                    "c": self.c,
                    "auxiliary": None
                    if self.auxiliary is None
                    else {
                        "order": self.auxiliary.order,
                        "e": self.auxiliary.a,
                        "f": self.auxiliary.b,
                        "delay": self.auxiliary.delay,
                        "loss": self.auxiliary.loss,
                    },
                    "ruu_path": self.ruu_path,
                    "ruu_closed_form_deviation": self.ruu_closed_form_deviation,
                    "mseq_period": self.mseq_period,
                    "mseq_amplitude": self.mseq_amplitude,
                    "window": self.window,
                    "n_used": self.n_used,
                    "refine_steps": self.refine_steps,
                    "refinement": self.refinement,
                    "start": self.start,
                    "std_errors": self.std_errors,
                    "dc_gain_std_error": self.dc_gain_std_error,
                    "one_pass": None if self.one_pass is None else _brief(self.one_pass),
                    "least_squares": None if self.least_squares is None else _brief(self.least_squares),
                    "n_residuals": int(self.residuals.size),
                }
            )
        )
        return d


def _brief(model: FmlsModel) -> dict:
    """``a``, ``b``, ``c``, ``loss`` and DC gain of a reference model (the one-pass or LS estimate)."""
    return {"a": model.a, "b": model.b, "c": model.c, "loss": model.loss, "dc_gain": model.dc_gain,
            "dc_gain_std_error": model.dc_gain_std_error}


# --------------------------------------------------------------------------------------------------
# input checks


def _check_orders(order: int, noise_order: int, delay: int) -> tuple[int, int, int]:
    """``order >= 1``, ``noise_order >= 0`` and ``delay >= 0`` as ints (here and in sysid.baselines_ls)."""
    return (
        integer("order", order, minimum=1),
        integer("noise_order", noise_order, minimum=0),
        integer("delay", delay, minimum=0),
    )


# --------------------------------------------------------------------------------------------------
# correlation sums (eq 10) without a regressor matrix


def _lag_block(
    x: np.ndarray, ox: int, nx: int, z: np.ndarray, oz: int, nz: int, t0: int, N: int, exact: bool, sym: bool
) -> np.ndarray:
    """``M[i, j] = sum_{t=t0}^{N-1} x[t - ox - i] * z[t - oz - j]`` for ``i < nx``, ``j < nz``.

    The first row and column are one dot product per lag (the correlation values of eq 10; the column
    comes from symmetry when ``sym``). The rest follow along the diagonals by end corrections,
    ``M[i+1, j+1] = M[i, j] + x[t0-ox-i-1] z[t0-oz-j-1] - x[N-ox-i-1] z[N-oz-j-1]`` (``exact``), or are
    copied, ``M[i+1, j+1] = M[i, j]`` (Toeplitz, ``exact=False``). No lagged copy of the data is made.
    """
    M = np.empty((nx, nz))
    xs = x[t0 - ox : N - ox]
    M[0, :] = [np.dot(xs, z[t0 - oz - j : N - oz - j]) for j in range(nz)]
    if sym:
        M[1:, 0] = M[0, 1:]
    else:
        zs = z[t0 - oz : N - oz]
        M[1:, 0] = [np.dot(x[t0 - ox - i : N - ox - i], zs) for i in range(1, nx)]
    if nx > 1 and nz > 1:
        if exact:
            i = np.arange(nx - 1)
            j = np.arange(nz - 1)
            D = np.outer(x[t0 - ox - 1 - i], z[t0 - oz - 1 - j]) - np.outer(
                x[N - ox - 1 - i], z[N - oz - 1 - j]
            )
            for r in range(nx - 1):
                M[r + 1, 1:] = M[r, :-1] + D[r]
        else:
            for r in range(nx - 1):
                M[r + 1, 1:] = M[r, :-1]
    return M


def _gram(u: np.ndarray, y: np.ndarray, p: int, d: int, t0: int, exact: bool) -> np.ndarray:
    """Sums ``Z = sum_{t=t0}^{N-1} z(t) z(t)^T`` of ``z(t) = [y(t), y(t-1..t-p), u(t-d..t-d-p+1)]``.

    ``4p + 1`` dot products of length ``N - t0`` plus O(p^2) end corrections (eq 10's correlation
    functions, windowed exactly as the regression is).
    """
    N = y.size
    Z = np.empty((2 * p + 1, 2 * p + 1))
    Z[: p + 1, : p + 1] = _lag_block(y, 0, p + 1, y, 0, p + 1, t0, N, exact, sym=True)
    Syu = _lag_block(y, 0, p + 1, u, d, p, t0, N, exact, sym=False)
    Z[: p + 1, p + 1 :] = Syu
    Z[p + 1 :, : p + 1] = Syu.T
    Z[p + 1 :, p + 1 :] = _lag_block(u, d, p, u, d, p, t0, N, exact, sym=True)
    return Z


def _checked_inv(M: np.ndarray, rcond_min: float = 1e-12) -> np.ndarray | None:
    """Inverse of a small matrix, or ``None`` when it is singular to working precision (1-norm rcond)."""
    try:
        Mi = np.linalg.inv(M)
    except np.linalg.LinAlgError:
        return None
    norm = np.abs(M).sum(axis=0).max() * np.abs(Mi).sum(axis=0).max()
    return Mi if np.isfinite(norm) and norm * rcond_min < 1.0 else None


# --------------------------------------------------------------------------------------------------
# m-sequence closed form (eqs 12, 14-17)


def detect_mseq(u: np.ndarray) -> tuple[float, int] | None:
    """Recognise a periodic binary maximal-length sequence ``+-a`` with one sample per chip.

    Parameters
    ----------
    u : array_like
        Input samples.

    Returns
    -------
    (float, int) or None
        ``(a, N_p)``: amplitude and period ``N_p = 2^k - 1`` (the shortest Mersenne period that ``u``
        repeats with, whose one period holds one more ``+a`` than ``-a`` or the reverse; ``u`` must be
        longer than one period), or ``None``.
    """
    u = np.asarray(u, dtype=float)
    if u.size < 3:
        return None
    a = float(abs(u[0]))
    if a == 0.0 or not np.all(np.abs(u) == a):
        return None
    for k in range(2, 32):
        Np = 2**k - 1
        if Np >= u.size:
            break
        if np.array_equal(u[Np:], u[:-Np]) and abs(abs(float(np.sum(u[:Np]))) - a) <= 1e-9 * a:
            return a, Np
    return None


def _mseq_params_from_ruu(Ruu: np.ndarray) -> tuple[float, int] | None:
    """``(a, N_p)`` if ``R_uu`` is the ideal m-sequence matrix ``a^2 [(1 + 1/N_p) I - 1 1^T / N_p]``."""
    p = Ruu.shape[0]
    if p == 1:
        return None  # a 1x1 R_uu carries no period information; the general solve is a division
    c0, c1 = float(Ruu[0, 0]), float(Ruu[0, 1])
    if not (c0 > 0 and c1 < 0):
        return None
    ideal = np.full((p, p), c1)
    np.fill_diagonal(ideal, c0)
    if np.max(np.abs(Ruu - ideal)) > 1e-9 * c0:
        return None
    Np_f = -c0 / c1
    Np = int(round(Np_f))
    if abs(Np_f - Np) > 1e-6 * Np or Np < 3 or (Np + 1) & Np != 0 or p >= Np + 1:
        return None
    return float(np.sqrt(c0)), Np


def _mseq_eta(a: float, Np: int, p: int) -> tuple[float, float]:
    """``eta_1, eta_2`` of eq 14, so that eq 12 reads ``R_uu^-1 = eta_2 I + eta_1 1 1^T``."""
    eta1 = Np / (a * a * (Np + 1) * (Np + 1 - p))
    eta2 = Np / (a * a * (Np + 1))
    return eta1, eta2


def _w_closed_form(Ruy: np.ndarray, eta1: float, eta2: float) -> np.ndarray:
    """``W = R_uy R_uu^-1`` with eq 12: ``W_ij = eta_1 r_i + eta_2 R_uy[i, j]`` (eqs 15-17).

    ``r_i`` is the i-th row sum of ``R_uy`` (eq 15 updates it along the Toeplitz rows; with exact
    window sums the rows are summed directly).
    """
    r = Ruy.sum(axis=1)
    return eta1 * r[:, None] + eta2 * Ruy


# --------------------------------------------------------------------------------------------------
# second stage (eqs 18-23)


def _second_stage_sums(e: np.ndarray, f: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """``X`` and ``z`` of eq 21 from the sums of eq 20.

    ``e = [1, e1, ..., ep]`` and ``f = [f1, ..., fp]`` (auxiliary coefficients, paper's indexing).
    """
    p = e.size - 1
    ff = np.zeros(p + 1 + n)
    ff[1 : p + 1] = f  # f_0 = 0, f_k = 0 beyond p
    ee = np.zeros(p + 1 + n)
    ee[: p + 1] = e  # e_0 = 1
    # eq 20, all lags at once: E_i = sum_{j>=0} e_j e_{j+i}; F_i = sum f_j f_{j+i};
    #                          S_i = sum_{j>=0} e_j f_{j+i}; T_i = sum_{j>=1} f_j e_{j+i}.
    K = ee.size - 1  # np.correlate(x, v, "full")[K + i] = sum_j x_{j+i} v_j
    Ei = np.correlate(ee, ee, "full")[K : K + n]
    Fi = np.correlate(ff, ff, "full")[K : K + n + 1]
    Si = np.correlate(ff, ee, "full")[K : K + n + 1]
    Ti = np.correlate(ee, ff, "full")[K : K + n]
    i, j = np.indices((n, n))
    X = np.empty((2 * n, 2 * n))
    X[:n, :n] = Fi[np.abs(i - j)]  # X1, Toeplitz
    X[n:, n:] = Ei[np.abs(i - j)]  # X3, Toeplitz
    # X2[i, j] = sum_k f_{k-i} e_{k-j}: T_{i-j} (i >= j), S_{j-i} (j > i)
    X2 = np.where(i >= j, Ti[np.clip(i - j, 0, None)], Si[np.clip(j - i, 0, None)])
    X[:n, n:] = -X2
    X[n:, :n] = -X2.T
    z = np.concatenate([-Fi[1 : n + 1], Si[1 : n + 1]])
    return X, z


def _block_solve_23(X: np.ndarray, z: np.ndarray, n: int) -> np.ndarray:
    """``theta = X^-1 z`` by the block inverse of eq 23."""
    X1, X2, X3 = X[:n, :n], -X[:n, n:], X[n:, n:]
    X3i = np.linalg.inv(X3)
    P0 = X2 @ X3i
    P1 = np.linalg.inv(X1 - P0 @ X2.T)
    P2 = P1 @ P0
    P3 = X3i + P0.T @ P2
    return np.concatenate([P1 @ z[:n] + P2 @ z[n:], P2.T @ z[:n] + P3 @ z[n:]])


def reduce_auxiliary(e: np.ndarray, f: np.ndarray, order: int) -> tuple[np.ndarray, np.ndarray]:
    """Second FMLS stage (eqs 18-23): ``(a, b)`` of order ``n`` from the auxiliary ``E, F``.

    Parameters
    ----------
    e : array_like
        ``[1, e1, ..., ep]`` (``E``).
    f : array_like
        ``[f1, ..., fp]`` (``F``, its coefficients from the input delay on).
    order : int
        ``n <= p``.

    Returns
    -------
    a, b : ndarray
        ``[1, a1, ..., an]`` and ``[b1, ..., bn]`` minimising ``||G theta - g||`` of eq 19 (``A F = B E``).
    """
    e = np.asarray(e, dtype=float)
    f = np.asarray(f, dtype=float)
    n = int(order)
    if e.size - 1 != f.size or n < 1 or n > f.size:
        raise ValueError("reduce_auxiliary needs e = [1, e1..ep], f = [f1..fp] and 1 <= order <= p")
    X, z = _second_stage_sums(e, f, n)
    try:
        theta = _block_solve_23(X, z, n)
    except np.linalg.LinAlgError as exc:
        raise ValueError(_MSG_SECOND_STAGE) from exc
    return np.concatenate([[1.0], theta[:n]]), theta[n:]


# --------------------------------------------------------------------------------------------------
# noise model and white residuals


def _noise_model_from_gram(
    Z: np.ndarray, a: np.ndarray, b: np.ndarray, m: int, p: int, L: int
) -> tuple[np.ndarray, float]:
    """AR noise model ``C`` of ``w = A y - B u`` and the mean square of ``C w``, from the sums ``Z``.

    ``w(t - k) = h_k^T z(t)`` for ``k = 0..m`` (``z`` as in :func:`_gram`: ``w`` needs ``y`` lags up to
    ``k + n <= p`` and ``u`` lags up to ``d + k + n - 1 <= d + p - 1``), so
    ``sum_t w(t-k) w(t-l) = h_k^T Z h_l`` over the regression's own sample range; ``C`` minimises
    ``sum_t (C w)(t)^2`` there (LS fit of an AR(m) model to the equation error).
    """
    n = a.size - 1
    H = np.zeros((2 * p + 1, m + 1))
    for k in range(m + 1):
        H[k : k + n + 1, k] = a
        H[p + 1 + k : p + 1 + k + b.size, k] = -b
    Mw = H.T @ Z @ H
    if m == 0:
        return np.array([1.0]), float(Mw[0, 0] / L)
    Mi = _checked_inv(Mw[1:, 1:])
    c_tail = np.zeros(m) if Mi is None else -(Mi @ Mw[1:, 0])  # no noise model if w is degenerate
    c = np.concatenate([[1.0], c_tail])
    return c, float(c @ Mw @ c / L)


# --------------------------------------------------------------------------------------------------
# prediction-error refinement: the minimiser of the white loss the model reports
#
# The ARARX model A y = B u + e / C has the one-step prediction error eps = C (A y - B u) (C is FIR:
# the predictor needs no recursion). Over the rows of the sums Z (z(t) as in _gram, order p = n + m),
# eps(t) = h^T z(t) with h = [C*A, -C*B] (polynomial products), so sum eps^2 = h^T Z h = |S h|^2 for
# any square root S^T S = Z: a least-squares problem with 2p + 1 residuals, exact at every record
# length, whose Jacobian S dh/dx is linear in the parameters x = [a1..an, b0..b_{n-1}, c1..cm].
# S is computed once per fit (_record_sqrt); no pass over the data during the search.


_QR_WORK = 2e8  # rows x columns^2 up to which the square root comes from a QR of the data rows
_GRAM_CONDITION = 1e8  # equilibrated Gram condition beyond which the QR is used at any length
_QR_CHUNK = 1 << 16  # rows per block of the chunked QR (memory: one block)


def _record_sqrt(u: np.ndarray, y: np.ndarray, p: int, d: int, t0: int, exact: bool) -> np.ndarray:
    """``S`` with ``S^T S = sum_t z(t) z(t)^T`` over ``t = t0 .. N-1`` (``z`` as in :func:`_gram`).

    From the correlation sums (an equilibrated eigen root of the Gram matrix) on long, well-conditioned
    records; from a QR of the rows ``z(t)`` (block by block, ``R`` of ``[R; next block]``, so memory stays
    one block) on short ones and wherever the Gram matrix is ill-conditioned, since squaring the
    condition number there loses the digits of a small white loss (flutter: order 10's loss 45 % low
    through the Gram matrix). ``window="correlation"`` always uses its Toeplitz sums.
    """
    Z = _gram(u, y, p, d, t0, exact)
    s = np.sqrt(np.clip(np.diag(Z), 0.0, None))
    s[s == 0] = 1.0
    w, V = np.linalg.eigh(Z / s[:, None] / s[None, :])
    k, rows = 2 * p + 1, y.size - t0
    well = w[0] > w[-1] / _GRAM_CONDITION
    if not exact or (well and rows * k * k > _QR_WORK):
        return (np.sqrt(np.clip(w, 0.0, None))[:, None] * V.T) * s[None, :]
    return _rows_sqrt(y, u[None, :], p, (d,), t0)


def _rows_sqrt(y: np.ndarray, U: np.ndarray, p: int, delays: tuple, t0: int) -> np.ndarray:
    """``R`` of a QR of the rows ``z(t) = [y(t..t-p), u_1(t-d_1..t-d_1-p+1), ..]``, ``t = t0 .. N-1``.

    Block by block (``R`` of ``[R; next block]``), so memory stays one block of ``_QR_CHUNK`` rows.
    """
    k = 1 + p * (1 + U.shape[0])
    R = np.zeros((0, k))
    for start in range(t0, y.size, _QR_CHUNK):
        stop = min(start + _QR_CHUNK, y.size)
        cols = [y[start - i : stop - i] for i in range(p + 1)]
        for u, d in zip(U, delays, strict=True):
            cols += [u[start - d - j : stop - d - j] for j in range(p)]
        R = scipy.linalg.qr(np.vstack([R, np.column_stack(cols)]), mode="r", check_finite=False)[0][:k]
    return R


def _split(x: np.ndarray, n: int, k: int = 1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``a = [1, a1..an]``, ``b``, ``c = [1, c1..cm]`` from ``x = [a1..an, b_1, .., b_k, c1..cm]``.

    ``b`` is ``[b0..b_{n-1}]`` for one input, ``(k, n)`` for ``k`` inputs (``x`` holds the rows in turn).
    """
    b = x[n : n + k * n]
    return np.r_[1.0, x[:n]], (b if k == 1 else b.reshape(k, n)), np.r_[1.0, x[n + k * n :]]


def _ararx_h(x: np.ndarray, n: int, m: int, k: int = 1) -> np.ndarray:
    """``h`` with ``eps(t) = h^T z(t)``: ``C A`` on ``y(t..t-p)``, ``-C B_i`` on ``u_i(t-d_i..t-d_i-p+1)``."""
    a, b, c = _split(x, n, k)
    return np.concatenate([np.convolve(c, a)] + [-np.convolve(c, bi) for bi in np.atleast_2d(b)])


def _ararx_dh(x: np.ndarray, n: int, m: int, k: int = 1) -> np.ndarray:
    """``dh / dx``: ``(1 + p (k + 1)) x (n (k + 1) + m)``, columns in the order of ``x``."""
    a, b, c = _split(x, n, k)
    B = np.atleast_2d(b)
    p, nab = n + m, n * (k + 1)
    D = np.zeros((1 + p * (k + 1), nab + m))
    for j in range(1, n + 1):
        D[j : j + m + 1, j - 1] = c  # d(C A)/d a_j: C shifted by j
    for i in range(k):
        off = p + 1 + i * p  # input i's block of z
        for j in range(n):
            D[off + j : off + j + m + 1, n + i * n + j] = -c  # d(-C B_i)/d b_ij
        for l in range(1, m + 1):
            D[off + l : off + l + n, nab + l - 1] = -B[i]  # d(-C B_i)/d c_l: B_i shifted by l
    for l in range(1, m + 1):
        D[l : l + n + 1, nab + l - 1] = a  # d(C A)/d c_l
    return D


_C_GRID = (-0.9, -0.6, -0.3, 0.3, 0.6, 0.9)  # roots r of the extra start points C = (1 - r q^-1)^m


def _theta_given_c(S: np.ndarray, c_tail: np.ndarray, n: int, k: int = 1) -> np.ndarray:
    """``x = [a, b, c]`` whose ``a, b`` minimise ``|S h|`` for the fixed noise model ``C`` (minimum norm).

    ``h`` is linear in ``a, b`` once ``C`` is fixed: ``h = h(0, 0, c) + dh/d(a, b) [a; b]`` (the prewhitened
    least squares of Clarke's GLS, solved exactly on the sums).
    """
    m, nab = c_tail.size, n * (k + 1)
    x = np.concatenate([np.zeros(nab), c_tail])
    D = S @ _ararx_dh(x, n, m, k)[:, :nab]
    theta = np.linalg.lstsq(D, -(S @ _ararx_h(x, n, m, k)), rcond=None)[0]
    return np.concatenate([theta, c_tail])


def _projected_jacobian(S: np.ndarray, x: np.ndarray, n: int, k: int = 1) -> np.ndarray:
    """Kaufman's variable-projection Jacobian of ``S h(theta(c), c)`` in ``c``: ``(I - D D^+) S dh/dc``."""
    nab = n * (k + 1)
    J = S @ _ararx_dh(x, n, x.size - nab, k)
    D, Jc = J[:, :nab], J[:, nab:]
    return Jc - D @ np.linalg.lstsq(D, Jc, rcond=None)[0]


@dataclass(frozen=True)
class _PemFit:
    """The white-loss minimiser: parameters, loss, which start it came from (``"fmls"``, ``"ls"`` or
    ``"grid"``) and the Gauss-Newton covariance; the least-squares model (``C = 1``) alike."""

    x: np.ndarray
    loss: float
    start: str
    covariance: np.ndarray
    ls: np.ndarray
    ls_loss: float
    ls_covariance: np.ndarray


def _pem_from_sqrt(
    S: np.ndarray, n: int, m: int, L: int, one_pass: np.ndarray | None, k: int = 1
) -> _PemFit:
    """Minimise ``mean eps^2`` (``eps = C (A y - sum_i B_i u_i)``) from the FMLS and least-squares starts.

    Variable projection: ``a, b`` are the exact least squares for a given ``C`` (:func:`_theta_given_c`),
    so the search runs over the ``m`` coefficients of ``C`` alone (``scipy.optimize.least_squares``,
    Levenberg-Marquardt on the projected residual ``S h(theta(c), c)`` with Kaufman's Jacobian): the full
    problem is ill-conditioned near pole-zero cancellations (hundreds of joint LM steps), the projected
    one is not. It runs from the one-pass FMLS ``C``, from ``C = 1`` (least squares) and from the best
    two of a grid of ``C``. Every accepted step lowers the loss, and the lowest end point wins, so the
    result's loss is at most that of every start, in particular of the least-squares model with
    ``C = 1`` on the same rows. ``covariance`` is ``sigma^2 (J^T J)^+`` of the full Jacobian at the
    minimum, ``sigma^2`` the loss times ``L / (L - n (k + 1) - m)``.
    """
    nab = n * (k + 1)

    def loss_of(x):
        r = S @ _ararx_h(x, n, m, k)
        return float(r @ r) / L

    def theta(c):
        return _theta_given_c(S, c, n, k)

    ls = theta(np.zeros(m))
    best_x, best_loss, best_start = ls, loss_of(ls), "ls"
    ls_loss = best_loss
    starts = [("ls", np.zeros(m))] + ([] if one_pass is None else [("fmls", one_pass[nab:])])
    if m:
        # the white loss is not convex in C: also start from the best two of C = (1 - r q^-1)^m on a grid
        grid = [np.poly(np.full(m, r))[1:] for r in _C_GRID]
        grid_loss = [loss_of(theta(c)) for c in grid]
        starts += [("grid", grid[i]) for i in np.argsort(grid_loss)[:2]]
    for name, c0 in starts if m else ():
        sol = scipy.optimize.least_squares(lambda c: S @ _ararx_h(theta(c), n, m, k), c0,
                                           jac=lambda c: _projected_jacobian(S, theta(c), n, k),
                                           method="lm", xtol=1e-13, ftol=1e-13, gtol=1e-13)
        candidates = [theta(sol.x)] + ([one_pass] if name == "fmls" else [])
        for x in candidates:
            v = loss_of(x)
            if np.isfinite(v) and v < best_loss:
                best_x, best_loss, best_start = x, v, name

    def cov(x, v, cols):
        J = (S @ _ararx_dh(x, n, m, k))[:, cols]
        return v * L / max(L - cols.size, 1) * scipy.linalg.pinvh(J.T @ J)

    return _PemFit(
        x=best_x,
        loss=best_loss,
        start=best_start,
        covariance=cov(best_x, best_loss, np.arange(nab + m)),
        ls=ls,
        ls_loss=ls_loss,
        ls_covariance=cov(ls, ls_loss, np.arange(nab)),
    )


def _one_pass_from_sqrt(
    S: np.ndarray, n: int, m: int, L: int, delays: tuple
) -> tuple[np.ndarray, ArxModel]:
    """The two FMLS stages for ``k`` inputs on the sums ``S^T S`` (the multi-input form of eqs 8 and 19).

    Stage 1: least squares of the auxiliary model ``E y = sum_i F_i u_i + e`` of order ``p = n + m``.
    Stage 2: ``A F_i = B_i E`` for every input, linear in ``a`` (shared) and the ``b_i``, stacked and solved
    by least squares (for one input this is eq 19, the system :func:`reduce_auxiliary` solves). ``C`` is
    then the LS AR(m) fit of the equation error. Returns ``x = [a, b, c]`` and the auxiliary model.
    """
    p, k = n + m, len(delays)
    sign = np.r_[np.ones(p), -np.ones(k * p)]  # regressors: +y lags (E), -u lags (F)
    alpha = np.linalg.lstsq(S[:, 1:] * sign, -S[:, 0], rcond=None)[0]
    e, F = np.r_[1.0, alpha[:p]], alpha[p:].reshape(k, p)
    rows, rhs = [], []
    for i in range(k):
        for q in range(p + n):  # coefficient of lag q: sum_j a_j F_i[q-j] - sum_j b_ij e[q-j] = -F_i[q]
            row = np.zeros(n * (k + 1))
            for j in range(1, n + 1):
                row[j - 1] = F[i, q - j] if 0 <= q - j < p else 0.0
            for j in range(n):
                row[n + i * n + j] = -e[q - j] if 0 <= q - j <= p else 0.0
            rows.append(row)
            rhs.append(-F[i, q] if q < p else 0.0)
    theta = np.linalg.lstsq(np.array(rows), np.array(rhs), rcond=None)[0]
    # C: h is linear in c with a, b fixed
    x0 = np.concatenate([theta, np.zeros(m)])
    Dc = S @ _ararx_dh(x0, n, m, k)[:, n * (k + 1) :]
    c_tail = np.linalg.lstsq(Dc, -(S @ _ararx_h(x0, n, m, k)), rcond=None)[0] if m else np.zeros(0)
    r = S[:, 1:] @ (alpha * sign) + S[:, 0]
    aux = ArxModel(order=p, a=e, b=F, delay=delays, loss=float(r @ r) / L)
    return np.concatenate([theta, c_tail]), aux


# --------------------------------------------------------------------------------------------------
# the numpy path


def _core_numpy(
    u: np.ndarray, y: np.ndarray, n: int, m: int, d: int, exact: bool, ruu: str, mseq: tuple | None
) -> tuple:
    """FMLS on numpy arrays, step by step as the paper writes it (the reference for the numba kernel)."""
    p = n + m
    t0 = max(p, d + p - 1)
    # eq 10: correlation sums (scaled by 1/L as in eq 9).
    Z = _gram(u, y, p, d, t0, exact)
    return _fmls_from_gram(Z, n, m, y.size - t0, ruu, mseq)


def _fmls_from_gram(Z: np.ndarray, n: int, m: int, L: int, ruu: str, mseq: tuple | None) -> tuple:
    """Both FMLS stages and the white loss from the sums ``Z`` of :func:`_gram` (order ``p = n + m``)."""
    p = n + m
    Ryy = Z[1 : p + 1, 1 : p + 1] / L
    Ruy = Z[1 : p + 1, p + 1 :] / L  # rows: y lags 1..p; columns: u lags d..d+p-1
    Ruu = Z[p + 1 :, p + 1 :] / L
    Qy = -Z[1 : p + 1, 0] / L  # regressor -y(t-i) times y(t)
    Qu = Z[0, p + 1 :] / L  # regressor u(t-d-j) times y(t)

    # R_uu^-1: closed form (eq 12) or solve.
    path, deviation, mseq_a, mseq_Np = RUU_SOLVE, float("nan"), float("nan"), None
    params = _mseq_params_from_ruu(Ruu) if ruu == "auto" else mseq
    if params is not None:
        path, (mseq_a, mseq_Np) = RUU_CLOSED_FORM, params
    if path == RUU_CLOSED_FORM:
        eta1, eta2 = _mseq_eta(mseq_a, mseq_Np, p)
        W = _w_closed_form(Ruy, eta1, eta2)  # eqs 14-17
        Qinv = eta2 * np.eye(p) + eta1 * np.ones((p, p))  # eq 12
        ideal = mseq_a**2 * ((1 + 1 / mseq_Np) * np.eye(p) - np.ones((p, p)) / mseq_Np)
        deviation = float(np.max(np.abs(Ruu - ideal)) / mseq_a**2)
    else:
        Qinv = _checked_inv(Ruu)
        if Qinv is None:
            raise ValueError(_msg_ruu_singular(p))
        W = Ruy @ Qinv

    # eqs 11, 13: blockwise R^-1; only the p x p Schur complement is inverted.
    R1 = _checked_inv(Ryy - W @ Ruy.T)  # Schur complement: the only other p x p inverse (eq 13)
    if R1 is None:
        raise ValueError(_msg_schur_singular(p))
    R2 = R1 @ W
    R3 = Qinv + W.T @ R2
    alpha = np.concatenate([R1 @ Qy + R2 @ Qu, R2.T @ Qy + R3 @ Qu])  # eq 9
    e_coef = np.concatenate([[1.0], alpha[:p]])
    f_coef = alpha[p:]
    aux_loss = float(Z[0, 0] / L - alpha @ np.concatenate([Qy, Qu]))

    # eqs 18-23
    a, b = reduce_auxiliary(e_coef, f_coef, n)

    # white one-step errors eps = C (A y - B u): C and the loss from the same sums Z (no data pass)
    c, loss = _noise_model_from_gram(Z, a, b, m, p, L)
    return e_coef, f_coef, aux_loss, a, b, c, loss, path, deviation, mseq_a, mseq_Np


def _msg_ruu_singular(p: int) -> str:
    return (
        f"the input is not persistently exciting of order {p} (R_uu is singular); "
        "use a richer input (e.g. sysid.signals.prbs) or lower order/noise_order"
    )


def _msg_schur_singular(p: int) -> str:
    return (
        f"the auxiliary normal equations of order {p} are singular: the output is (nearly) an exact "
        "function of the input at this order, so E = C A and F = C B share an undetermined factor; "
        "use a lower noise_order (0 for noise-free data) or order"
    )


_MSG_SECOND_STAGE = (
    "FMLS second stage is singular: the auxiliary model has (near-)common factors of A and B "
    "beyond the noise filter; try a lower order"
)


# --------------------------------------------------------------------------------------------------
# the numba kernel: the same steps as _core_numpy, compiled, so that small-matrix overhead does not
# dominate at moderate N (the O(N) work is the 4p + 1 BLAS dot products in either path)


@njit(cache=True)
def _nb_lag_block(x, ox, nx, z, oz, nz, t0, N, exact, sym, M, r0, c0):  # pragma: no cover - jitted
    L = N - t0
    for j in range(nz):
        M[r0, c0 + j] = np.dot(x[t0 - ox : t0 - ox + L], z[t0 - oz - j : t0 - oz - j + L])
    for i in range(1, nx):
        if sym:
            M[r0 + i, c0] = M[r0, c0 + i]
        else:
            M[r0 + i, c0] = np.dot(x[t0 - ox - i : t0 - ox - i + L], z[t0 - oz : t0 - oz + L])
    for i in range(nx - 1):
        for j in range(nz - 1):
            v = M[r0 + i, c0 + j]
            if exact:
                v += x[t0 - ox - i - 1] * z[t0 - oz - j - 1] - x[N - ox - i - 1] * z[N - oz - j - 1]
            M[r0 + i + 1, c0 + j + 1] = v


@njit(cache=True)
def _nb_inv(M):  # pragma: no cover - jitted
    """Gauss-Jordan inverse with partial pivoting; ``ok`` is False when singular (1-norm rcond < 1e-12)."""
    n = M.shape[0]
    A = M.copy()
    Inv = np.eye(n)
    for col in range(n):
        piv = col
        best = abs(A[col, col])
        for r in range(col + 1, n):
            if abs(A[r, col]) > best:
                best = abs(A[r, col])
                piv = r
        if best == 0.0 or not np.isfinite(best):
            return Inv, False
        if piv != col:
            for k in range(n):
                A[col, k], A[piv, k] = A[piv, k], A[col, k]
                Inv[col, k], Inv[piv, k] = Inv[piv, k], Inv[col, k]
        dd = A[col, col]
        for k in range(n):
            A[col, k] /= dd
            Inv[col, k] /= dd
        for r in range(n):
            if r != col:
                f = A[r, col]
                if f != 0.0:
                    for k in range(n):
                        A[r, k] -= f * A[col, k]
                        Inv[r, k] -= f * Inv[col, k]
    nm = 0.0
    ni = 0.0
    for j in range(n):
        sm = 0.0
        si = 0.0
        for i in range(n):
            sm += abs(M[i, j])
            si += abs(Inv[i, j])
        nm = max(nm, sm)
        ni = max(ni, si)
    prod = nm * ni
    return Inv, bool(np.isfinite(prod) and prod * 1e-12 < 1.0)


@njit(cache=True)
def _nb_mm(A, B):  # pragma: no cover - jitted
    n, k = A.shape
    m = B.shape[1]
    C = np.zeros((n, m))
    for i in range(n):
        for j in range(m):
            s = 0.0
            for r in range(k):
                s += A[i, r] * B[r, j]
            C[i, j] = s
    return C


@njit(cache=True)
def _nb_mv(A, x):  # pragma: no cover - jitted
    out = np.zeros(A.shape[0])
    for i in range(A.shape[0]):
        s = 0.0
        for r in range(A.shape[1]):
            s += A[i, r] * x[r]
        out[i] = s
    return out


@njit(cache=True)
def _nb_core(u, y, n, m, d, exact, mode, mseq_a, mseq_np):  # pragma: no cover - jitted
    """Returns (status, path, e, f, aux_loss, a, b, c, loss, deviation, mseq_a, mseq_np).

    ``mode``: 0 auto, 1 closed form with the given ``(mseq_a, mseq_np)``, 2 solve. ``status``: 0 ok,
    1 ``R_uu`` singular, 2 Schur complement singular, 3 second stage singular. ``path``: 0 solve,
    1 closed form.
    """
    p = n + m
    N = y.size
    t0 = max(p, d + p - 1)
    L = N - t0
    q = 2 * p + 1
    nan = np.nan
    # eq 10: the sums Z over t = t0..N-1 of z(t) = [y(t), y(t-1..t-p), u(t-d..t-d-p+1)]
    Z = np.empty((q, q))
    _nb_lag_block(y, 0, p + 1, y, 0, p + 1, t0, N, exact, True, Z, 0, 0)
    _nb_lag_block(y, 0, p + 1, u, d, p, t0, N, exact, False, Z, 0, p + 1)
    for i in range(p + 1):
        for j in range(p):
            Z[p + 1 + j, i] = Z[i, p + 1 + j]
    _nb_lag_block(u, d, p, u, d, p, t0, N, exact, True, Z, p + 1, p + 1)
    Ryy = np.empty((p, p))
    Ruy = np.empty((p, p))
    Ruu = np.empty((p, p))
    Qy = np.empty(p)
    Qu = np.empty(p)
    for i in range(p):
        Qy[i] = -Z[1 + i, 0] / L
        Qu[i] = Z[0, p + 1 + i] / L
        for j in range(p):
            Ryy[i, j] = Z[1 + i, 1 + j] / L
            Ruy[i, j] = Z[1 + i, p + 1 + j] / L
            Ruu[i, j] = Z[p + 1 + i, p + 1 + j] / L
    e0 = np.zeros(p + 1)
    f0 = np.zeros(p)
    a0 = np.zeros(n + 1)
    b0 = np.zeros(n)
    c0 = np.zeros(m + 1)
    # R_uu^-1 (eq 12 or solve)
    path = 0
    if mode == 1:
        path = 1
    elif mode == 0 and p > 1:
        r00 = Ruu[0, 0]
        r01 = Ruu[0, 1]
        if r00 > 0 and r01 < 0:
            dev = 0.0
            for i in range(p):
                for j in range(p):
                    dev = max(dev, abs(Ruu[i, j] - (r00 if i == j else r01)))
            if dev <= 1e-9 * r00:
                npf = -r00 / r01
                npi = int(np.round(npf))
                if abs(npf - npi) <= 1e-6 * npi and npi >= 3 and ((npi + 1) & npi) == 0 and p < npi + 1:
                    path = 1
                    mseq_a = np.sqrt(r00)
                    mseq_np = npi
    deviation = nan
    if path == 1:
        a2 = mseq_a * mseq_a
        eta1 = mseq_np / (a2 * (mseq_np + 1) * (mseq_np + 1 - p))  # eq 14
        eta2 = mseq_np / (a2 * (mseq_np + 1))
        Qinv = eta1 * np.ones((p, p)) + eta2 * np.eye(p)  # eq 12
        W = np.empty((p, p))
        deviation = 0.0
        for i in range(p):
            ri = 0.0
            for j in range(p):
                ri += Ruy[i, j]  # eq 15
            for j in range(p):
                W[i, j] = eta1 * ri + eta2 * Ruy[i, j]  # eqs 16-17
                ideal = a2 * ((1.0 + 1.0 / mseq_np) if i == j else 0.0) - a2 / mseq_np
                deviation = max(deviation, abs(Ruu[i, j] - ideal) / a2)
    else:
        Qinv, ok = _nb_inv(Ruu)
        if not ok:
            return 1, path, e0, f0, nan, a0, b0, c0, nan, nan, nan, 0
        W = _nb_mm(Ruy, Qinv)
    # eqs 11, 13
    R1, ok = _nb_inv(Ryy - _nb_mm(W, Ruy.T.copy()))
    if not ok:
        return 2, path, e0, f0, nan, a0, b0, c0, nan, nan, nan, 0
    R2 = _nb_mm(R1, W)
    R3 = Qinv + _nb_mm(W.T.copy(), R2)
    alpha_e = _nb_mv(R1, Qy) + _nb_mv(R2, Qu)  # eq 9
    alpha_f = _nb_mv(R2.T.copy(), Qy) + _nb_mv(R3, Qu)
    aux_loss = Z[0, 0] / L
    for i in range(p):
        aux_loss -= alpha_e[i] * Qy[i] + alpha_f[i] * Qu[i]
    e = np.empty(p + 1)
    e[0] = 1.0
    e[1:] = alpha_e
    f = alpha_f.copy()
    # eq 20 (e_0 = 1, f_0 = 0; indices beyond p are zero)
    ee = np.zeros(p + n + 1)
    ff = np.zeros(p + n + 1)
    ee[: p + 1] = e
    ff[1 : p + 1] = f
    Ei = np.zeros(n + 1)
    Fi = np.zeros(n + 1)
    Si = np.zeros(n + 1)
    Ti = np.zeros(n + 1)
    for i in range(n + 1):
        for j in range(p + 1):
            Ei[i] += ee[j] * ee[j + i]
            Fi[i] += ff[j] * ff[j + i]
            Si[i] += ee[j] * ff[j + i]
            Ti[i] += ff[j] * ee[j + i]
    # eq 21-22: X = [[X1, -X2], [-X2^T, X3]], z = [-F_1..-F_n, S_1..S_n]
    X1 = np.empty((n, n))
    X2 = np.empty((n, n))
    X3 = np.empty((n, n))
    for i in range(n):
        for j in range(n):
            X1[i, j] = Fi[abs(i - j)]
            X3[i, j] = Ei[abs(i - j)]
            X2[i, j] = Ti[i - j] if i >= j else Si[j - i]
    z1 = -Fi[1 : n + 1]
    z2 = Si[1 : n + 1].copy()
    # eq 23
    X3i, ok3 = _nb_inv(X3)
    P0 = _nb_mm(X2, X3i)
    P1, ok1 = _nb_inv(X1 - _nb_mm(P0, X2.T.copy()))
    if not (ok1 and ok3):
        return 3, path, e, f, aux_loss, a0, b0, c0, nan, deviation, mseq_a, mseq_np
    P2 = _nb_mm(P1, P0)
    P3 = X3i + _nb_mm(P0.T.copy(), P2)
    th_a = _nb_mv(P1, z1) + _nb_mv(P2, z2)
    th_b = _nb_mv(P2.T.copy(), z1) + _nb_mv(P3, z2)
    a = np.empty(n + 1)
    a[0] = 1.0
    a[1:] = th_a
    b = th_b
    # noise model C and white loss from Z (as _noise_model_from_gram)
    H = np.zeros((q, m + 1))
    for k in range(m + 1):
        for i in range(n + 1):
            H[k + i, k] = a[i]
        for j in range(n):
            H[p + 1 + k + j, k] = -b[j]
    Mw = _nb_mm(H.T.copy(), _nb_mm(Z, H))
    c = np.zeros(m + 1)
    c[0] = 1.0
    if m > 0:
        Mi, okc = _nb_inv(Mw[1:, 1:].copy())
        if okc:
            c[1:] = -_nb_mv(Mi, Mw[1:, 0].copy())
    loss = 0.0
    for i in range(m + 1):
        for j in range(m + 1):
            loss += c[i] * Mw[i, j] * c[j]
    return 0, path, e, f, aux_loss, a, b, c, loss / L, deviation, mseq_a, mseq_np


def _core_numba_call(
    u: np.ndarray, y: np.ndarray, n: int, m: int, d: int, exact: bool, ruu: str, mseq: tuple | None
) -> tuple:
    """Run :func:`_nb_core` and translate its status and path codes (same outputs as ``_core_numpy``)."""
    mode = {"auto": 0, "closed_form": 1, "solve": 2}[ruu]
    ma, mn = (float(mseq[0]), int(mseq[1])) if mseq is not None else (0.0, 0)
    status, path, e, f, aux_loss, a, b, c, loss, deviation, ma, mn = _nb_core(
        u, y, n, m, d, exact, mode, ma, mn
    )
    p = n + m
    if status == 1:
        raise ValueError(_msg_ruu_singular(p))
    if status == 2:
        raise ValueError(_msg_schur_singular(p))
    if status == 3:
        raise ValueError(_MSG_SECOND_STAGE)
    if path == 1:
        return (
            e,
            f,
            float(aux_loss),
            a,
            b,
            c,
            float(loss),
            RUU_CLOSED_FORM,
            float(deviation),
            float(ma),
            int(mn),
        )
    return e, f, float(aux_loss), a, b, c, float(loss), RUU_SOLVE, float("nan"), float("nan"), None


# --------------------------------------------------------------------------------------------------


def fmls_orders(
    u: np.ndarray,
    y: np.ndarray,
    *,
    min_order: int = 1,
    max_order: int,
    noise_order: int,
    delay: int = 1,
    dt: float = 1.0,
    refine: int | str = "pem",
    engine: str = "numba",
) -> tuple[list[FmlsModel], int, tuple[int, int]]:
    """FMLS of every order ``min_order..max_order`` on one common sample range (for order selection).

    Each order's ``loss`` is its white one-step prediction error ``mean (C (A y - B u))^2`` over the same
    equations ``t = t0 .. N-1``, ``t0 = max_order + noise_order + max(delay_i - 1, 0)`` (the start-up of the
    largest order), so criteria compare like with like. By default (``refine="pem"``) each loss is the
    minimum of the white loss, reached from the one-pass FMLS estimate and from least squares: it is at
    most the loss of the LS model (``C = 1``) of the same order on the same rows, so a criterion never
    sees FMLS fit worse than LS (the one-pass loss sits above its minimum by the estimation error, and
    on a record the ARARX model does not describe, above LS's).

    Parameters
    ----------
    u, y : array_like
        Input and output records; ``u`` as ``(N, k)`` for ``k >= 2`` inputs (then ``b`` is ``(k, n)``, the
        one-pass stages run in their multi-input form and ``refine`` must be ``"pem"``).
    min_order, max_order : int
        Orders ``n`` swept.
    noise_order : int
        ``m``, the same for every order.
    delay : int or sequence of int
        Input delay in samples (one per input for several).
    dt : float
        Sample time in seconds.
    refine : int or "pem"
        As in :func:`fmls`.
    engine : {"numba", "numpy"}
        As in :func:`fmls`.

    Returns
    -------
    models : list of FmlsModel
        One per order (without residual vectors).
    n_equations : int
        ``N - t0``, the same for every order.
    sample_range : (int, int)
        ``(t0, N - 1)``.
    """
    n_min = integer("min_order", min_order, minimum=1)
    n_max = integer("max_order", max_order, minimum=1)
    m = integer("noise_order", noise_order, minimum=0)
    if n_min > n_max:
        raise ValueError(f"min_order ({n_min}) must not exceed max_order ({n_max})")
    if np.ndim(u) == 2 and np.shape(u)[1] > 1:  # several inputs: columns of u
        U = np.asarray(u, dtype=float).T
        y = np.asarray(y, dtype=float)
        if y.ndim != 1 or y.size != U.shape[1] or not (np.all(np.isfinite(U)) and np.all(np.isfinite(y))):
            raise ValueError("fmls_orders needs y (N,) and u (N, k) of finite values")
        delays = tuple(integer("delay", dd, minimum=0) for dd in np.broadcast_to(delay, (U.shape[0],)))
        if refine != "pem":
            raise ValueError("several inputs: fmls_orders takes refine='pem' only")
        return _miso_orders(np.ascontiguousarray(U), y, n_min, n_max, m, delays, dt)
    u, y = siso_record(np.ravel(u) if np.ndim(u) == 2 else u, y)
    d = integer("delay", delay if np.ndim(delay) == 0 else np.ravel(delay)[0], minimum=0)
    t0c = n_max + m + max(d - 1, 0)
    models = []
    for n in range(n_min, n_max + 1):
        k = t0c - (n + m + max(d - 1, 0))  # drop k samples: this order's first equation is then t0c
        models.append(
            fmls(
                u[k:],
                y[k:],
                order=n,
                noise_order=m,
                delay=d,
                dt=dt,
                refine=refine,
                residuals=False,
                engine=engine,
            )
        )
    return models, int(y.size - t0c), (int(t0c), int(y.size - 1))


DC_GAIN_Z = 3.0  # |g_fmls - g_ls| beyond this many standard errors of the difference: a warning


def sweep_notes(models: list[FmlsModel], selected: FmlsModel) -> list[str]:
    """Warnings about an FMLS order sweep: orders without a one-pass estimate; DC gain against LS.

    Parameters
    ----------
    models : list of FmlsModel
        Every order's model (``refine="pem"``).
    selected : FmlsModel
        The selected order's model.

    Returns
    -------
    list of str
        Plain-language notes. The DC-gain note appears when ``|g - g_LS|`` exceeds ``DC_GAIN_Z`` times
        ``sqrt(se^2 + se_LS^2)`` (both standard errors by the delta method from each model's covariance;
        the two estimates come from one record, so this is a screen, not an exact test).
    """
    notes = []
    singular = [mod.order for mod in models if mod.refinement == "pem" and mod.one_pass is None]
    if singular:
        notes.append(f"fmls: the one-pass normal equations of orders {', '.join(map(str, singular))} are "
                     "singular (input not persistently exciting of order n + noise_order); their white-loss "
                     "minimum was searched from least squares alone")
    ls = selected.least_squares
    if ls is None:
        return notes
    gains = zip(*(np.atleast_1d(v) for v in (selected.dc_gain, selected.dc_gain_std_error, ls.dc_gain,
                                              ls.dc_gain_std_error)), strict=True)
    for i, (g, se, g_ls, se_ls) in enumerate(gains):
        which = "" if selected.n_inputs == 1 else f" of input {i}"
        if np.isfinite(g) and np.isfinite(g_ls) and not abs(g - g_ls) <= DC_GAIN_Z * np.hypot(se, se_ls):
            notes.append(f"fmls and least squares disagree in DC gain{which} at order {selected.order}: "
                         f"{g:.4g} +- {se:.2g} against {g_ls:.4g} +- {se_ls:.2g} (more than "
                         f"{DC_GAIN_Z:g} standard errors apart): either the noise is coloured and least "
                         "squares is biased, or the noise model C takes low-frequency behaviour of the "
                         "plant; compare both on validation data")
    return notes


def required_samples(order: int, noise_order: int, delay: int = 1) -> int:
    """Shortest record :func:`fmls` accepts: the ``t0 = p + max(d-1, 0)`` start-up samples plus ``4p + 1``.

    Parameters
    ----------
    order, noise_order : int
        ``n`` and ``m`` (``p = n + m``).
    delay : int
        Input delay in samples.

    Returns
    -------
    int
        ``p + max(delay - 1, 0) + 4 p + 1`` (two equations per auxiliary parameter, plus one).
    """
    p = int(order) + int(noise_order)
    return p + max(int(delay) - 1, 0) + 4 * p + 1


def fmls(
    u: np.ndarray,
    y: np.ndarray,
    *,
    order: int,
    noise_order: int,
    delay: int = 1,
    dt: float = 1.0,
    window: str = "exact",
    ruu: str = "auto",
    residuals: bool = True,
    engine: str = "numba",
    refine: int | str = 0,
) -> FmlsModel:
    """Fast multi-step least squares (paper 001): consistent ARX estimates under coloured noise.

    Parameters
    ----------
    u, y : array_like
        Input and output records (1-D, equal length ``N``).
    order : int
        ``n``: degree of ``A`` and number of ``b`` coefficients.
    noise_order : int
        ``m``: order of the whitening filter ``C`` (``C A v`` white). The auxiliary model has order
        ``p = m + n``.
    delay : int
        Input delay in samples (1 = the paper's ``B = b1 q^-1 + ...``).
    dt : float
        Sample time in seconds (carried into the model).
    window : {"exact", "correlation"}
        ``exact``: correlation sums over exactly the regression's samples (equals direct MSLS);
        ``correlation``: the Toeplitz correlation form of eq 10 (one value per lag).
    ruu : {"auto", "closed_form", "solve"}
        How ``R_uu^-1`` is obtained. ``auto``: the m-sequence closed form (eq 12) when the data's
        ``R_uu`` *is* the ideal m-sequence matrix (a ``+-a`` m-sequence, one sample per chip, the sums
        covering whole periods), else a Cholesky solve. ``closed_form``: eq 12 whenever ``u`` is a
        periodic ``+-a`` m-sequence (:func:`detect_mseq`), even if the window is not whole periods (the
        paper's approximation; the deviation is reported); raises if ``u`` is not one. ``solve``: always
        solve.
    residuals : bool
        Return the white one-step residuals ``eps`` (two FIR passes over the data). ``loss`` and the
        noise model ``c`` come from the correlation sums either way.
    engine : {"numba", "numpy"}
        ``numba``: one compiled kernel for the sums and the small matrix algebra (fast at every N);
        ``numpy``: the same steps in numpy, written equation by equation (the reference).
    refine : int or "pem"
        An int: prewhitened least-squares steps after FMLS (0 = the paper's FMLS): filter ``u``, ``y`` by
        the fitted ``C``, re-solve ``A``, ``B`` by LS, refit ``C`` (Clarke's generalised LS, started at the
        consistent FMLS estimate); each step lowers the white loss. ``"pem"``: the minimiser of the white
        loss itself (prediction-error ARARX fit by Levenberg-Marquardt, ``scipy.optimize.least_squares``,
        on the same correlation sums), started from the one-pass FMLS estimate and from least squares
        with ``C = 1``; its loss is at most that of both. The one-pass estimate is kept in ``one_pass``,
        the LS model in ``least_squares``; where the one-pass normal equations are singular the minimiser
        starts from LS alone (no error where LS solves). :func:`sysid.order_sweep` with
        ``estimator="fmls"`` uses ``"pem"``.

    Returns
    -------
    FmlsModel
        ``a``, ``b``, ``delay``, ``loss`` (mean square of ``eps = C (A y - B u)``), the auxiliary model,
        ``residuals``, the noise model ``c``, and ``ruu_path`` (which ``R_uu^-1`` path ran).
    """
    u, y = siso_record(u, y)
    n, m, d = _check_orders(order, noise_order, delay)
    window = choice("window", window, ("exact", "correlation"))
    ruu = choice("ruu", ruu, ("auto", "closed_form", "solve"))
    engine = choice("engine", engine, ("numba", "numpy"))
    pem = isinstance(refine, str)
    if pem:
        choice("refine", refine, ("pem",))
        refine = 0
    refine = integer("refine", refine, minimum=0)
    p = m + n
    N = y.size
    t0 = max(p, d + p - 1)  # first t with y(t-p) and u(t-d-p+1) measured
    L = N - t0
    if y.size - t0 < 4 * p + 1:
        raise ValueError(
            f"record too short: {N} samples leave {L} equations for {2 * p} auxiliary parameters "
            f"(order {n} + noise_order {m}); need at least {t0 + 4 * p + 1} samples"
        )
    exact = window == "exact"

    # R_uu^-1 path: the closed form is forced only on a recognised m-sequence input
    mseq = None
    if ruu == "closed_form":
        mseq = detect_mseq(u)
        if mseq is None:
            raise ValueError(
                "ruu='closed_form' needs a periodic binary m-sequence input (+-a, one sample per chip, "
                "more than one whole period); use ruu='auto' or 'solve' for this input"
            )
        if p >= mseq[1] + 1:
            raise ValueError(f"the m-sequence period {mseq[1]} is too short for auxiliary order {p}")
    core = _core_numba_call if engine == "numba" else _core_numpy
    try:
        out = core(u, y, n, m, d, exact, ruu, mseq)
    except ValueError:
        if not pem:
            raise
        out = None  # the one-pass normal equations are singular: the minimiser starts from LS alone
    extra: dict = {}
    if out is None:
        a, b, c = np.r_[1.0, np.zeros(n)], np.zeros(n), np.r_[1.0, np.zeros(m)]
        auxiliary, path, deviation, mseq_a, mseq_Np = None, RUU_SOLVE, float("nan"), float("nan"), None
    else:
        e_coef, f_coef, aux_loss, a, b, c, loss, path, deviation, mseq_a, mseq_Np = out
        auxiliary = ArxModel(order=p, a=e_coef, b=f_coef, delay=d, loss=aux_loss, dt=dt)
    if refine:
        a, b, c, loss = _prewhitened_refinement(u, y, a, b, c, n, m, d, t0, exact, refine)
    if pem:
        one_pass = None if out is None else FmlsModel(order=n, a=a, b=b, delay=d, loss=loss, dt=dt,
                                                      noise_order=m, c=c, n_used=L)
        S = _record_sqrt(u, y, p, d, t0, exact)
        a, b, c, loss, extra = _pem_model_fields(S, n, m, d, L, dt, one_pass)
    if residuals:
        CA = np.convolve(c, a)
        CB = np.convolve(c, np.concatenate([np.zeros(d), b]))
        eps = np.convolve(y, CA)[t0:N] - np.convolve(u, CB)[t0:N]
        eps.flags.writeable = False  # owned by the result: FmlsModel keeps it without a copy
    else:
        eps = np.zeros(0)
    return FmlsModel(
        order=n,
        a=a,
        b=b,
        delay=d,
        loss=loss,
        dt=dt,
        noise_order=m,
        c=c,
        auxiliary=auxiliary,
        residuals=eps,
        ruu_path=path,
        ruu_closed_form_deviation=deviation,
        mseq_period=mseq_Np,
        mseq_amplitude=mseq_a,
        window=window,
        n_used=L,
        estimator="fmls",
        refine_steps=refine,
        refinement="pem" if pem else ("gls" if refine else "none"),
        **extra,
    )


def _pem_model_fields(
    S: np.ndarray, n: int, m: int, d, L: int, dt: float, one_pass: FmlsModel | None
) -> tuple[np.ndarray, np.ndarray, np.ndarray, float, dict]:
    """``a, b, c, loss`` of the white-loss minimiser and the ``FmlsModel`` fields that describe it.

    ``d``: the delay (one input) or the tuple of delays (``k`` inputs, ``b`` then ``(k, n)``).
    """
    k = 1 if np.ndim(d) == 0 else len(d)
    x0 = None if one_pass is None else np.concatenate([one_pass.a[1:], np.ravel(one_pass.b), one_pass.c[1:]])
    fit = _pem_from_sqrt(S, n, m, L, x0, k)
    a, b, c = _split(fit.x, n, k)
    a_ls, b_ls, _ = _split(fit.ls, n, k)
    ls = FmlsModel(order=n, a=a_ls, b=b_ls, delay=d, loss=fit.ls_loss, dt=dt, noise_order=0, n_used=L,
                   estimator="ls", covariance=fit.ls_covariance)
    return a, b, c, fit.loss, {"start": fit.start, "one_pass": one_pass, "least_squares": ls,
                               "covariance": fit.covariance}


def _miso_orders(
    U: np.ndarray, y: np.ndarray, n_min: int, n_max: int, m: int, delays: tuple, dt: float
) -> tuple[list[FmlsModel], int, tuple[int, int]]:
    """:func:`fmls_orders` for ``k >= 2`` inputs ``U`` (``(k, N)``): one QR of the largest order's rows,
    every order's square root a column subset of it (the same rows ``t0 .. N-1`` for all)."""
    k, N = U.shape
    p_max = n_max + m
    t0 = max(p_max, max(d + p_max - 1 for d in delays))
    L = N - t0
    R = _rows_sqrt(y, U, p_max, delays, t0)
    models = []
    for n in range(n_min, n_max + 1):
        p = n + m
        cols = np.concatenate([np.arange(p + 1)] + [p_max + 1 + i * p_max + np.arange(p) for i in range(k)])
        S = R[:, cols]
        x1, aux = _one_pass_from_sqrt(S, n, m, L, delays)
        r = S @ _ararx_h(x1, n, m, k)
        a1, b1, c1 = _split(x1, n, k)
        aux = dataclasses.replace(aux, dt=dt)
        one_pass = FmlsModel(order=n, a=a1, b=b1, delay=delays, loss=float(r @ r) / L, dt=dt, noise_order=m,
                             c=c1, auxiliary=aux, n_used=L) if np.all(np.isfinite(x1)) else None
        a, b, c, loss, extra = _pem_model_fields(S, n, m, delays, L, dt, one_pass)
        models.append(FmlsModel(order=n, a=a, b=b, delay=delays, loss=loss, dt=dt, noise_order=m, c=c,
                                auxiliary=aux, ruu_path=RUU_DIRECT, n_used=L, refinement="pem", **extra))
    return models, int(L), (int(t0), int(N - 1))


def _prewhitened_refinement(
    u: np.ndarray,
    y: np.ndarray,
    a: np.ndarray,
    b: np.ndarray,
    c: np.ndarray,
    n: int,
    m: int,
    d: int,
    t0: int,
    exact: bool,
    steps: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """Prewhitened LS steps from the FMLS estimate (Clarke's generalised LS iteration).

    Each step filters ``y`` and ``u`` by the current noise model ``C``, solves the order-n LS problem
    ``A (C y) = B (C u)`` exactly on the auxiliary model's sample range ``t0 .. N-1`` (where the filtered
    samples need no data before the record), then refits ``C`` to the new equation error there. Neither
    half can raise the white loss ``mean (C (A y - B u))^2``, so the loss never increases.
    """
    p = n + m
    L = y.size - t0
    Z = _gram(u, y, p, d, t0, exact)
    c, loss = _noise_model_from_gram(Z, a, b, m, p, L)
    for _ in range(steps):
        yf = scipy.signal.lfilter(c, [1.0], y)
        uf = scipy.signal.lfilter(c, [1.0], u)
        Zf = _gram(uf, yf, n, d, t0, exact)
        R = np.empty((2 * n, 2 * n))
        R[:n, :n] = Zf[1 : n + 1, 1 : n + 1]
        R[:n, n:] = -Zf[1 : n + 1, n + 1 :]
        R[n:, :n] = -Zf[n + 1 :, 1 : n + 1]
        R[n:, n:] = Zf[n + 1 :, n + 1 :]
        Q = np.concatenate([-Zf[1 : n + 1, 0], Zf[0, n + 1 :]])
        Ri = _checked_inv(R)
        if Ri is None:
            break
        theta = Ri @ Q
        a_new = np.concatenate([[1.0], theta[:n]])
        b_new = theta[n:]
        c_new, loss_new = _noise_model_from_gram(Z, a_new, b_new, m, p, L)
        if not loss_new <= loss * (1 + 1e-12):
            break
        a, b, c, loss = a_new, b_new, c_new, loss_new
    return a, b, c, loss
