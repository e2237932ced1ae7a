"""Batch closed-loop subspace estimate on a whole record (``closed_loop_subspace(..., mode="batch")``).

For time-invariant data the recursive tracker's memory only costs accuracy. Here the same identified
object, the closed loop ``r -> y`` (``r`` the external reference, uncorrelated with the noise, so the
estimate is consistent in closed loop), is estimated once from the whole record:

1. past and future block-Hankel matrices of ``r`` and ``y`` with ``M = hankel_rows`` block rows each
   (``U_p, U_f, Y_p, Y_f``; channels scaled to unit variance, means removed);
2. the part of the future outputs orthogonal to the future references, against the past
   ``W_p = [U_p; Y_p]`` as instruments (the paper's projection ``Y Pi_perp(U)`` without forgetting, with
   the past as instrument so the output noise does not enter the column space):
   ``S_yw|u = S_yw - S_yu S_uu^-1 S_uw`` and likewise ``S_ww|u``, ``S_yy|u`` (covariances over the
   ``N - 2M + 1`` columns);
3. the weighted SVD (Van Overschee & De Moor's unifying theorem): ``cva`` (canonical variate analysis,
   default) ``S_yy|u^-1/2 S_yw|u S_ww|u^-1/2``, ``n4sid`` ``S_yw|u S_ww|u^-1/2``; the first ``n`` left
   singular vectors span the extended observability matrix ``Gamma`` (``cva``: ``S_yy|u^1/2 U_n``);
4. ``A = pinv(Gamma_1) Gamma_2`` (shift invariance, eq 10), ``C`` = the first block row;
5. ``B``, the initial state and the output offsets by linear least squares on the simulation error of
   ``y = C x``, ``x(k+1) = A x(k) + B r(k)`` over the estimation samples (the output-error fit the
   validation then measures);
6. optionally (``refine``) the poles and ``C`` refined on the same simulation error
   (:func:`refine_output_error`), started from the subspace estimate.

:func:`mode_support` is the order/mode check: a mode is kept when it is found again, within tolerance,
with a different number of Hankel rows, and when its share of the simulated output is not negligible.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numba import njit
from scipy.signal import lfilter

from sysid._jsonable import jsonable
from sysid.modes import continuous_poles
from sysid.subspace.preprocess import hankel_columns

__all__ = ["WEIGHTINGS", "BatchFit", "BatchSubspaceResult", "batch_fit", "batch_subspace",
           "fit_input_response", "keep_modes", "mode_shares", "mode_support", "refine_output_error",
           "simulate_lti", "stationarity"]

WEIGHTINGS = ("cva", "n4sid")


@dataclass(frozen=True)
class BatchFit:
    """One batch estimate in scaled units: ``A`` (n x n), ``C`` (m x n), ``singular_values``."""

    A: np.ndarray
    C: np.ndarray
    singular_values: np.ndarray


def _inv_sqrt_and_sqrt(S: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``S^-1/2`` and ``S^1/2`` of a symmetric positive semi-definite matrix (eigenvalues floored)."""
    lam, V = np.linalg.eigh(0.5 * (S + S.T))
    lam = np.maximum(lam, 1e-12 * max(lam.max(), 1e-300))
    return (V / np.sqrt(lam)) @ V.T, (V * np.sqrt(lam)) @ V.T


def batch_fit(Rs: np.ndarray, Ys: np.ndarray, order: int, hankel_rows: int,
              weighting: str = "cva") -> BatchFit:
    """``A`` and ``C`` of the closed loop from a whole (scaled, mean-free) record (module doc, steps 1-4).

    Parameters
    ----------
    Rs, Ys : ndarray, shapes (N, references), (N, outputs)
        Reference and output, zero mean.
    order : int
        State dimension ``n``.
    hankel_rows : int
        Block rows ``M`` of the past and of the future.
    weighting : {"cva", "n4sid"}
        Weighting of the SVD.

    Returns
    -------
    BatchFit
        ``A``, ``C`` and all singular values of the weighted matrix (for ``cva`` the canonical
        correlations between the past and the future, given the future references).
    """
    M = hankel_rows
    N, r = Rs.shape
    m = Ys.shape[1]
    K = N - 2 * M + 1
    Hr = hankel_columns(Rs, 2 * M)[:, :K]
    Hy = hankel_columns(Ys, 2 * M)[:, :K]
    # rows: future references, past references, past outputs, future outputs
    H = np.vstack([Hr[r * M:], Hr[:r * M], Hy[:m * M], Hy[m * M:]])
    S = H @ H.T / K
    a, b = r * M, r * M + (r + m) * M
    Suu, Suw, Suy = S[:a, :a], S[:a, a:b], S[:a, b:]
    Sww, Swy, Syy = S[a:b, a:b], S[a:b, b:], S[b:, b:]
    ridge = 1e-10 * np.trace(Suu) / a * np.eye(a)
    X = np.linalg.solve(Suu + ridge, np.hstack([Suw, Suy]))
    Xw, Xy = X[:, :b - a], X[:, b - a:]
    Sww_u = Sww - Suw.T @ Xw
    Swy_u = Swy - Suw.T @ Xy
    Syy_u = Syy - Suy.T @ Xy
    Ww, _ = _inv_sqrt_and_sqrt(Sww_u)
    if weighting == "cva":
        Wy, Wy_inv = _inv_sqrt_and_sqrt(Syy_u)
        U, s, _ = np.linalg.svd(Wy @ Swy_u.T @ Ww)
        Gamma = Wy_inv @ U[:, :order]
    else:
        U, s, _ = np.linalg.svd(Swy_u.T @ Ww)
        Gamma = U[:, :order] * np.sqrt(s[:order])
    A = np.linalg.lstsq(Gamma[:-m], Gamma[m:], rcond=None)[0]
    return BatchFit(A, Gamma[:m].copy(), s)


@njit(cache=True)
def _state_responses(A: np.ndarray, C: np.ndarray, rs: np.ndarray, start: int,
                     stop: int) -> tuple:
    """Output responses over ``[start, stop)`` of ``x(k+1) = A x(k) + B r(k)``, ``y = C x``, to each entry
    of ``B`` (zero initial state) and to each entry of the initial state ``x(start)`` (zero input):
    arrays (L, m, n, r) and (L, m, n)."""
    n = A.shape[0]
    m = C.shape[0]
    r = rs.shape[1]
    L = stop - start
    forced = np.zeros((L, m, n, r))
    free = np.zeros((L, m, n))
    X = np.zeros((n, n, r))  # X[:, a, c]: state response to B = e_a e_c^T
    x0 = np.eye(n)          # column i: free response to x(start) = e_i
    for t in range(L):
        for i in range(m):
            for a in range(n):
                acc = 0.0
                for j in range(n):
                    acc += C[i, j] * x0[j, a]
                free[t, i, a] = acc
                for c in range(r):
                    acc = 0.0
                    for j in range(n):
                        acc += C[i, j] * X[j, a, c]
                    forced[t, i, a, c] = acc
        Xn = np.zeros((n, n, r))
        x0n = np.zeros((n, n))
        for i in range(n):
            for j in range(n):
                aij = A[i, j]
                for a in range(n):
                    x0n[i, a] += aij * x0[j, a]
                    for c in range(r):
                        Xn[i, a, c] += aij * X[j, a, c]
        for a in range(n):
            for c in range(r):
                Xn[a, a, c] += rs[start + t, c]
        X = Xn
        x0 = x0n
    return forced, free


@njit(cache=True)
def simulate_lti(A: np.ndarray, B: np.ndarray, C: np.ndarray, rs: np.ndarray, x0: np.ndarray, start: int,
                 stop: int) -> np.ndarray:
    """``y(k) = C x(k)``, ``x(k+1) = A x(k) + B r(k)`` from ``x(start) = x0``; rows ``[start, stop)`` of an
    (N, m) array (zero elsewhere)."""
    N = rs.shape[0]
    out = np.zeros((N, C.shape[0]))
    x = x0.copy()
    for t in range(start, stop):
        out[t] = C @ x
        x = A @ x + B @ rs[t]
    return out


def fit_input_response(A: np.ndarray, C: np.ndarray, Rs: np.ndarray, Ys: np.ndarray, start: int,
                       stop: int, *, fit_b: bool = True, B: np.ndarray | None = None,
                       feedthrough: bool = False, D: np.ndarray | None = None
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``B`` and ``D`` (when ``fit_b``; ``D`` only with ``feedthrough``), the initial state ``x(start)`` and
    the output offsets by least squares on the simulation error of ``y = C x + D r`` over
    ``[start, stop)`` (module doc, step 5).

    Parameters
    ----------
    A, C : ndarray
        The realisation's ``A`` (n x n) and ``C`` (m x n).
    Rs, Ys : ndarray, shapes (N, r), (N, m)
        Reference and output (any offsets: they are fitted).
    start, stop : int
        Samples fitted.
    fit_b : bool
        Fit ``B`` (and ``D``); otherwise ``B`` and ``D`` (given) are kept and only the initial state and
        offsets are fitted.
    B : ndarray, optional
        The given ``B`` when ``fit_b`` is False.
    feedthrough : bool
        With ``fit_b``: fit a direct term ``D`` too (else ``D = 0``).
    D : ndarray, optional
        The given ``D`` (m x r) when ``fit_b`` is False; default zero.

    Returns
    -------
    B : ndarray (n x r)
    x0 : ndarray (n,)
    offsets : ndarray (m,)
    D : ndarray (m x r)
    """
    n, m, r = A.shape[0], C.shape[0], Rs.shape[1]
    L = stop - start
    rs = np.ascontiguousarray(Rs, dtype=float)
    forced, free = _state_responses(np.ascontiguousarray(A), np.ascontiguousarray(C), rs, start, stop)
    target = Ys[start:stop].astype(float)
    cols = [free.reshape(L * m, n), np.kron(np.ones((L, 1)), np.eye(m))]
    fit_d = fit_b and feedthrough
    if fit_b:
        cols.insert(0, forced.reshape(L * m, n * r))
    else:
        target = target - np.einsum("tiac,ac->ti", forced, B)
        if D is not None:
            target = target - rs[start:stop] @ np.asarray(D, dtype=float).T
    if fit_d:
        cols.append(np.kron(rs[start:stop], np.eye(m)))  # row t: [r_1(t) I_m, ..., r_r(t) I_m]
    Phi = np.hstack(cols)
    scale = np.linalg.norm(Phi, axis=0)
    scale[scale == 0] = 1.0
    sol = np.linalg.lstsq(Phi / scale, target.ravel(), rcond=None)[0] / scale
    k = n * r if fit_b else 0
    B_out = sol[:k].reshape(n, r) if fit_b else np.asarray(B, dtype=float)
    if fit_d:
        D_out = sol[k + n + m:].reshape(r, m).T
    elif not fit_b and D is not None:
        D_out = np.asarray(D, dtype=float)
    else:
        D_out = np.zeros((m, r))
    return B_out, sol[k:k + n], sol[k + n:k + n + m], D_out


def mode_shares(A: np.ndarray, B: np.ndarray, C: np.ndarray, Rs: np.ndarray, start: int, stop: int,
                dt: float) -> list[dict]:
    """Each complex mode's share of the simulated output (modal decomposition ``A = V diag(lambda) V^-1``).

    Parameters
    ----------
    A, B, C : ndarray
        Realisation (scaled units).
    Rs : ndarray, shape (N, r)
        Reference (scaled).
    start, stop : int
        Samples simulated.
    dt : float
        Sample time, s.

    Returns
    -------
    list of dict
        Per complex pair (upper half-plane pole): ``pole`` (complex), ``frequency_hz``,
        ``damping_ratio``, ``share`` (the pair's part of the simulated output over its total, in the
        2-norm over all outputs), and ``states`` (indices of the pair's eigenvalues).
    """
    lam, V = np.linalg.eig(A)
    Vi = np.linalg.inv(V)
    rs = Rs[start:stop]
    total = simulate_lti(A, B, C, np.ascontiguousarray(Rs), np.zeros(A.shape[0]), start, stop)[start:stop]
    norm = max(float(np.linalg.norm(total)), 1e-300)
    out = []
    for i, li in enumerate(lam):
        if li.imag <= 1e-12:
            continue
        j = int(np.argmin(np.abs(lam - np.conj(li)) + (np.arange(len(lam)) == i)))
        part = np.zeros_like(total, dtype=complex)
        for k in (i, j):
            b = Vi[k] @ B  # (r,) input to modal state k
            xk = lfilter([0.0, 1.0], [1.0, -lam[k]], rs @ b)
            part += np.outer(xk, C @ V[:, k])
        s = continuous_poles(np.array([li]), dt)[0]
        out.append({"pole": complex(li), "frequency_hz": float(abs(s.imag) / (2 * np.pi)),
                    "damping_ratio": float(-s.real / abs(s)),
                    "share": float(np.linalg.norm(part.real) / norm), "states": (i, j)})
    out.sort(key=lambda d: d["frequency_hz"])
    return out


# mode check (mode_check=True): a complex mode is supported when the estimate with MODE_CHECK_ROWS x the
# Hankel rows has a mode within MODE_MOVE (relative s-plane distance) and damping within MODE_DAMPING_MOVE
# (relative, or 0.005 absolute), and when its share of the simulated output is at least MODE_MIN_SHARE
MODE_CHECK_ROWS = 1.5
MODE_MOVE = 0.03
MODE_DAMPING_MOVE = 0.5
MODE_MIN_SHARE = 0.02
# refine: the share of the estimation samples held out to accept the output-error refinement
REFINE_HOLDOUT = 0.2


def _s_plane(lam: complex, dt: float) -> complex:
    return complex(continuous_poles(np.array([lam]), dt)[0])


# stationarity test (forgetting="auto"): at most STATIONARITY_WINDOWS windows of at least twice the
# samples a batch estimate needs; stationary when every mode of the whole part (share >= MODE_MIN_SHARE)
# has a mode within STATIONARITY_MOVE (relative s-plane distance) in every window. Measured (docs):
# time-invariant records <= 0.018, the paper's time-varying simulations >= 0.19 at 4 windows
STATIONARITY_WINDOWS = 4
STATIONARITY_MOVE = 0.05


def _window_modes(Rs: np.ndarray, Ys: np.ndarray, order: int, hankel_rows: int, dt: float) -> list[dict]:
    Rc = np.ascontiguousarray(Rs - Rs.mean(axis=0))
    Yc = np.ascontiguousarray(Ys - Ys.mean(axis=0))
    fit = batch_fit(Rc, Yc, order, hankel_rows, "cva")
    B, _, _, _ = fit_input_response(fit.A, fit.C, Rc, Yc, 0, len(Rc))
    return mode_shares(fit.A, B, fit.C, Rc, 0, len(Rc), dt)


def stationarity(Rs: np.ndarray, Ys: np.ndarray, *, dt: float, order: int, hankel_rows: int) -> dict:
    """Whether a record's dynamics are time-invariant: the batch modes of consecutive windows against
    those of the whole record (what ``forgetting="auto"`` decides on).

    The record is cut into ``K = min(STATIONARITY_WINDOWS, N // (2 need))`` windows, ``need = 2 M +
    2 (references + outputs) M`` the samples of one batch estimate; each window and the whole record get
    a CVA batch estimate of the same order and Hankel rows. Every complex mode of the whole record's
    estimate that carries at least ``MODE_MIN_SHARE`` of its simulated output is looked for in every
    window (nearest mode, relative s-plane distance ``|s_w - s| / |s|``). The record is stationary when
    the largest distance is at most ``STATIONARITY_MOVE``; with fewer than 2 windows it cannot be tested.

    Parameters
    ----------
    Rs, Ys : ndarray, shapes (N, r), (N, m)
        Reference and output (scaled or not: each window is centred; the modes do not depend on scale).
    dt : float
        Sample time, s.
    order, hankel_rows : int
        ``n`` and ``M`` of the estimates.

    Returns
    -------
    dict
        ``stationary`` (True, False, or None when not testable), ``windows`` (K), ``window_samples``,
        ``max_move`` (the largest distance; None when nothing was compared or a window has no complex
        mode), ``tolerance``, and
        ``modes``: per compared mode its ``frequency_hz``, ``damping_ratio`` (whole record), ``move``
        (largest distance over the windows) and the nearest window modes' ``window_frequency_hz`` and
        ``window_damping_ratio`` (how far the data pin the mode down: on robot_arm the first mode's
        damping is 0.0028 on the whole estimation part and 0.0033 / 0.0012 on its halves).
    """
    N, r = Rs.shape
    m = Ys.shape[1]
    need = 2 * hankel_rows + 2 * (r + m) * hankel_rows
    K = min(STATIONARITY_WINDOWS, N // (2 * need))
    out: dict = {"stationary": None, "windows": int(K), "window_samples": int(N // K) if K else 0,
                 "max_move": None, "tolerance": STATIONARITY_MOVE, "modes": []}
    if K < 2:
        return out
    whole = [md for md in _window_modes(Rs, Ys, order, hankel_rows, dt) if md["share"] >= MODE_MIN_SHARE]
    L = N // K
    moves = np.zeros(len(whole))
    nearest: list[list[tuple[float, float] | None]] = [[] for _ in whole]
    for w in range(K):
        cand = [_s_plane(md["pole"], dt)
                for md in _window_modes(Rs[w * L:(w + 1) * L], Ys[w * L:(w + 1) * L], order, hankel_rows, dt)]
        for i, md in enumerate(whole):
            s = _s_plane(md["pole"], dt)
            dist = [abs(c - s) / abs(s) for c in cand]
            moves[i] = max(moves[i], min(dist, default=np.inf))
            c = cand[int(np.argmin(dist))] if cand else None
            nearest[i].append(None if c is None else (abs(c.imag) / (2 * np.pi), -c.real / abs(c)))
    out["modes"] = [{"frequency_hz": md["frequency_hz"], "damping_ratio": md["damping_ratio"],
                     "move": float(v) if np.isfinite(v) else None,  # None: no complex mode in a window
                     "window_frequency_hz": [None if c is None else float(c[0]) for c in near],
                     "window_damping_ratio": [None if c is None else float(c[1]) for c in near]}
                    for md, v, near in zip(whole, moves, nearest, strict=True)]
    out["max_move"] = (float(moves.max()) if np.isfinite(moves.max()) else None) if len(whole) else None
    out["stationary"] = bool(not len(whole) or moves.max() <= STATIONARITY_MOVE)
    return out


def mode_support(modes: list[dict], other: np.ndarray, dt: float) -> list[dict]:
    """Mark each mode of :func:`mode_shares` ``supported`` or not, with the ``reason`` (module doc).

    Parameters
    ----------
    modes : list of dict
        :func:`mode_shares` of the estimate to check.
    other : ndarray
        ``A`` of the estimate with a different number of Hankel rows.
    dt : float
        Sample time, s.

    Returns
    -------
    list of dict
        The same entries with ``supported`` (bool), ``moved`` (relative s-plane distance to the nearest
        mode of ``other``, or None) and ``reason`` (None when supported).
    """
    lam2 = np.linalg.eigvals(other)
    cand = [_s_plane(v, dt) for v in lam2 if v.imag > 1e-12]
    out = []
    for md in modes:
        s = _s_plane(md["pole"], dt)
        reason = None
        moved = None
        if cand:
            dist = [abs(c - s) / abs(s) for c in cand]
            c = cand[int(np.argmin(dist))]
            moved = float(min(dist))
            z2 = -c.real / abs(c)
            dz = abs(z2 - md["damping_ratio"])
            if moved > MODE_MOVE or dz > max(MODE_DAMPING_MOVE * md["damping_ratio"], 0.005):
                reason = (f"moves with the Hankel rows (nearest mode at {MODE_CHECK_ROWS:g}x the rows: "
                          f"{abs(c.imag) / (2 * np.pi):.4g} Hz, damping {z2:.3g})")
        else:
            reason = f"no complex mode at {MODE_CHECK_ROWS:g}x the Hankel rows"
        if reason is None and md["share"] < MODE_MIN_SHARE:
            reason = f"{100 * md['share']:.2g} % of the simulated output (< {100 * MODE_MIN_SHARE:g} %)"
        out.append(md | {"supported": reason is None, "moved": moved, "reason": reason})
    return out


def keep_modes(A: np.ndarray, C: np.ndarray, drop: list[tuple[int, int]]) -> tuple[np.ndarray, np.ndarray]:
    """Modal truncation: ``A``, ``C`` restricted to the invariant subspace without the dropped pairs.

    Parameters
    ----------
    A, C : ndarray
        Realisation.
    drop : list of (int, int)
        Eigenvalue index pairs (as in :func:`mode_shares`) of the modes to remove.

    Returns
    -------
    A, C : ndarray
        Of order ``n - 2 len(drop)``, in a real modal basis (2 x 2 blocks for complex pairs).
    """
    lam, V = np.linalg.eig(A)
    gone = {k for pair in drop for k in pair}
    basis = []
    for i, li in enumerate(lam):
        if i in gone or li.imag < -1e-12:
            continue
        if li.imag > 1e-12:
            basis += [V[:, i].real, V[:, i].imag]
        else:
            basis.append(V[:, i].real)
    T = np.column_stack(basis)
    return np.linalg.lstsq(T, A @ T, rcond=None)[0], C @ T


@dataclass(frozen=True)
class BatchSubspaceResult:
    """Result of ``closed_loop_subspace(..., mode="batch")``: one time-invariant realisation.

    Attributes
    ----------
    dt : float
        Sample time, s.
    params : dict
        The effective parameters.
    A, B, C : ndarray, shapes (n, n), (n, references), (outputs, n)
        The closed loop ``r -> y`` (``B``, ``C`` in physical units), after the mode check if asked.
    modes : list of dict
        Per complex mode: ``mean_frequency_hz`` (damped), ``mean_natural_frequency_hz``,
        ``mean_damping_ratio`` (the names of the recursive result's summary), ``share`` of the simulated
        output; with the mode check also ``supported``, ``moved`` and ``reason``.
    dropped_modes : list of dict
        Modes the mode check removed (same keys).
    singular_values : ndarray
        Of the weighted projection (``cva``: canonical correlations of past and future given the future
        reference): a gap after the ``n``-th says the order.
    estimation_stop, validation_start : int
        Samples ``[0, estimation_stop)`` estimated the model; the simulation is measured from
        ``validation_start`` (equal unless no validation start was given: then the whole record is both).
    fit_percent : ndarray, shape (outputs,)
        Validation fit (same definition as the recursive result).
    time, simulated_output, measured_output, residuals : ndarray
        As in the recursive result (``simulated_output`` NaN before the validation start).
    feedback, open_loop, feedback_estimated : as in the recursive result (``open_loop`` holds ``modes``).
    warnings : tuple of str
    D : ndarray, shape (outputs, references), optional
        The direct term of ``y = C x + D r`` (physical units): fitted with ``feedthrough=True``, else zero.
    """

    dt: float
    params: dict
    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    modes: list
    dropped_modes: list
    singular_values: np.ndarray
    estimation_stop: int
    validation_start: int
    fit_percent: np.ndarray
    time: np.ndarray
    simulated_output: np.ndarray
    measured_output: np.ndarray
    residuals: np.ndarray
    feedback: np.ndarray | None = None
    open_loop: dict | None = None
    feedback_estimated: bool = False
    info: dict = field(default_factory=dict)
    warnings: tuple[str, ...] = ()
    D: np.ndarray | None = None

    def to_dict(self, include_arrays: bool = False) -> dict:
        """JSON-ready document; ``time`` and the outputs only with ``include_arrays=True``.

        Parameters
        ----------
        include_arrays : bool
            Include the N-long arrays (times, outputs, residuals).

        Returns
        -------
        dict
        """
        doc: dict = {
            "method": "closed_loop_subspace", "mode": "batch", "dt": self.dt, "params": self.params,
            "n_samples": int(self.time.shape[0]), "n_modes": len(self.modes), "modes": self.modes,
            "dropped_modes": self.dropped_modes, "singular_values": self.singular_values[:40],
            "estimation_samples": self.estimation_stop, "validation_start_s": self.validation_start * self.dt,
            "fit_percent": self.fit_percent, "A": self.A, "B": self.B, "C": self.C, "D": self.D,
            "feedback": self.feedback, "feedback_estimated": self.feedback_estimated,
            "open_loop": self.open_loop, "info": self.info, "warnings": list(self.warnings),
        }
        if include_arrays:
            for name in ("time", "simulated_output", "measured_output", "residuals"):
                doc[name] = getattr(self, name)
        return jsonable(doc)


def _summaries(A: np.ndarray, B: np.ndarray, C: np.ndarray, Rs: np.ndarray, stop: int, dt: float) -> list:
    out = []
    for md in mode_shares(A, B, C, Rs, 0, stop, dt):
        fn = md["frequency_hz"] / np.sqrt(max(1.0 - md["damping_ratio"] ** 2, 1e-300))
        out.append(md | {"mean_frequency_hz": md["frequency_hz"], "mean_natural_frequency_hz": fn,
                         "mean_damping_ratio": md["damping_ratio"]})
    return out


def _public(md: dict) -> dict:
    keep = ("mean_frequency_hz", "mean_natural_frequency_hz", "mean_damping_ratio", "share", "supported",
            "moved", "reason")
    return {k: md[k] for k in keep if k in md}


def batch_subspace(Rs: np.ndarray, Ys: np.ndarray, *, dt: float, order: int, hankel_rows: int,
                   weighting: str, mode_check: bool, v0: int | None, refine: bool = False,
                   feedthrough: bool = False, progress: Callable[[float], None] | None = None) -> dict:
    """The batch estimate on scaled channels (module doc): ``A, B, C`` (scaled units), the modes, the
    dropped modes, the singular values and the scaled simulated output from the validation start.

    Parameters
    ----------
    Rs, Ys : ndarray, shapes (N, r), (N, m)
        Reference and output, each channel scaled to unit variance.
    dt : float
        Sample time, s.
    order, hankel_rows : int
        ``n`` and ``M``.
    weighting : {"cva", "n4sid"}
        SVD weighting.
    mode_check : bool
        Drop the modes :func:`mode_support` does not support (and refit ``B``).
    refine : bool
        Finish with :func:`refine_output_error` (the poles and ``C`` by output-error least squares).
    feedthrough : bool
        Fit a direct term ``D`` (``y = C x + D r``) with ``B`` (else ``D = 0``).
    v0 : int or None
        First validation sample: samples before it estimate the model; None: the whole record estimates
        and is simulated.
    progress : callable, optional
        Called with the fraction done (0-1].

    Returns
    -------
    dict
        ``A, B, C, D, modes, dropped, singular_values, stop, v0, ysim`` (scaled), ``losses`` (the
        simulation-error loss before and after the refinement, or None).
    """
    N = Rs.shape[0]
    stop = N if v0 is None else v0
    v0 = 0 if v0 is None else v0
    mu_r, mu_y = Rs[:stop].mean(axis=0), Ys[:stop].mean(axis=0)
    Rc, Yc = Rs - mu_r, Ys - mu_y
    fit = batch_fit(Rc[:stop], Yc[:stop], order, hankel_rows, weighting)
    if progress is not None:
        progress(0.4)
    A, C = fit.A, fit.C
    B, _, _, D = fit_input_response(A, C, Rc, Yc, 0, stop, feedthrough=feedthrough)
    modes = _summaries(A, B, C, Rc, stop, dt)
    dropped: list[dict] = []
    if mode_check:
        rows2 = int(round(MODE_CHECK_ROWS * hankel_rows))
        if stop - 2 * rows2 + 1 < 2 * (Rs.shape[1] + Ys.shape[1]) * rows2:
            rows2 = max(hankel_rows - max(2, hankel_rows // 4), (order + Ys.shape[1] - 1) // Ys.shape[1] + 1)
        other = batch_fit(Rc[:stop], Yc[:stop], order, rows2, weighting).A
        modes = mode_support(modes, other, dt)
        dropped = [md for md in modes if not md["supported"]]
        if 2 * len(dropped) >= A.shape[0]:  # nothing would be left: keep the model, the reasons say why
            dropped = []
        if dropped:
            A, C = keep_modes(A, C, [md["states"] for md in dropped])
            B, _, _, D = fit_input_response(A, C, Rc, Yc, 0, stop, feedthrough=feedthrough)
            modes = mode_support(_summaries(A, B, C, Rc, stop, dt), other, dt)
    losses = None
    if refine:
        A, C, *losses = refine_output_error(A, C, Rc, Yc, stop, feedthrough=feedthrough)
        B, _, _, D = fit_input_response(A, C, Rc, Yc, 0, stop, feedthrough=feedthrough)
        checked = {round(md["mean_frequency_hz"], 6): md for md in modes}
        modes = _summaries(A, B, C, Rc, stop, dt)
        if mode_check:  # the supported/moved verdicts of the subspace estimate, by the nearest mode
            for md in modes:
                f = md["mean_frequency_hz"]
                near = min(checked.values(), key=lambda c, f=f: abs(c["mean_frequency_hz"] - f))
                md |= {k: near[k] for k in ("supported", "moved", "reason")}
    if progress is not None:
        progress(0.8)
    n = A.shape[0]
    L = min(N - v0, max(2 * hankel_rows, 4 * n))
    _, x0, _, _ = fit_input_response(A, C, Rc, Yc, v0, v0 + L, fit_b=False, B=B, D=D)
    ysim = simulate_lti(A, B, C, np.ascontiguousarray(Rc), x0, v0, N) + mu_y
    ysim[v0:] += Rc[v0:] @ D.T
    ysim[v0:] += (Ys[v0:] - ysim[v0:]).mean(axis=0)
    return {"A": A, "B": B, "C": C, "D": D, "modes": [_public(md) for md in modes],
            "dropped": [_public(md) for md in dropped], "singular_values": fit.singular_values,
            "stop": stop, "v0": v0, "ysim": ysim, "losses": losses}


def _modal_form(A: np.ndarray, C: np.ndarray) -> tuple[np.ndarray, np.ndarray, list[int]]:
    """Real modal form of ``(A, C)``: pole parameters ``theta`` (``rho, angle`` per complex pair, the pole
    per real eigenvalue), ``C`` in that basis, and the block sizes (2 or 1)."""
    lam, V = np.linalg.eig(A)
    basis, theta, sizes = [], [], []
    for i, li in enumerate(lam):
        if li.imag > 1e-12:
            basis += [V[:, i].real, V[:, i].imag]
            theta += [abs(li), abs(np.angle(li))]
            sizes.append(2)
        elif abs(li.imag) <= 1e-12:
            basis.append(V[:, i].real)
            theta.append(li.real)
            sizes.append(1)
    T = np.column_stack(basis)
    return np.array(theta), C @ T, sizes


def _modal_a(theta: np.ndarray, sizes: list[int]) -> np.ndarray:
    n = sum(sizes)
    A = np.zeros((n, n))
    i = k = 0
    for size in sizes:
        if size == 2:
            rho, ang = theta[k], theta[k + 1]
            c, s = rho * np.cos(ang), rho * np.sin(ang)
            A[i:i + 2, i:i + 2] = [[c, s], [-s, c]]
        else:
            A[i, i] = theta[k]
        i += size
        k += size
    return A


def refine_output_error(A: np.ndarray, C: np.ndarray, Rs: np.ndarray, Ys: np.ndarray, stop: int,
                        holdout: float = REFINE_HOLDOUT, max_evaluations: int = 200,
                        feedthrough: bool = False) -> tuple[np.ndarray, np.ndarray, float, float]:
    """Output-error refinement of a subspace estimate: the poles (real modal form) and ``C`` by
    trust-region least squares (``scipy.optimize.least_squares``, poles kept inside the unit circle) on the
    simulation error over the first ``1 - holdout`` of ``[0, stop)``, with ``B``, the initial state and the
    output offsets solved linearly at every step (variable projection, :func:`fit_input_response`). The
    result is kept only when its simulation error on the held-out last ``holdout`` of the samples (the
    model simulated on from the fitted part) is no larger than the start's on every output.

    Parameters
    ----------
    A, C : ndarray
        The subspace estimate (start).
    Rs, Ys : ndarray, shapes (N, r), (N, m)
        Reference and output (scaled).
    stop : int
        Samples of the estimation part.
    holdout : float
        Fraction of ``[0, stop)`` held out to accept or refuse the refinement.
    max_evaluations : int
        Bound on the residual evaluations.
    feedthrough : bool
        Fit a direct term ``D`` with ``B`` at every step.

    Returns
    -------
    A, C : ndarray
        Refined (real modal basis), or the start when the refinement does not lower the held-out loss.
    loss_start, loss : float
        Held-out sum of squared simulation errors of the start and of the result (equal when refused).
    """
    from scipy.optimize import least_squares

    theta0, C0, sizes = _modal_form(A, C)
    nt = len(theta0)
    fit_stop = int(round((1.0 - holdout) * stop))
    rs = np.ascontiguousarray(Rs)

    def unpack(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return _modal_a(p[:nt], sizes), p[nt:].reshape(C0.shape)

    def errors(p: np.ndarray, upto: int) -> np.ndarray:
        Ap, Cp = unpack(p)
        B, x0, off, D = fit_input_response(Ap, Cp, Rs, Ys, 0, fit_stop, feedthrough=feedthrough)
        return simulate_lti(Ap, B, Cp, rs, x0, 0, upto)[:upto] + rs[:upto] @ D.T + off - Ys[:upto]

    lo, hi = [], []
    for size in sizes:  # rho in (0, 1), angle in (0, pi); a real pole in (-1, 1)
        lo += [0.0, 0.0] if size == 2 else [-1.0 + 1e-9]
        hi += [1.0 - 1e-9, np.pi] if size == 2 else [1.0 - 1e-9]
    p0 = np.r_[np.clip(theta0, np.array(lo) + 1e-12, np.array(hi) - 1e-12), C0.ravel()]
    lo += [-np.inf] * C0.size
    hi += [np.inf] * C0.size
    sol = least_squares(lambda p: errors(p, fit_stop).ravel(), p0, bounds=(lo, hi), method="trf",
                        max_nfev=max_evaluations, x_scale="jac")
    start = np.sum(errors(p0, stop)[fit_stop:] ** 2, axis=0)
    loss = np.sum(errors(sol.x, stop)[fit_stop:] ** 2, axis=0)
    better = bool(np.all(np.isfinite(loss)) and np.all(loss <= start))
    Ap, Cp = unpack(sol.x if better else p0)
    return Ap, Cp, float(start.sum()), float(loss.sum()) if better else float(start.sum())
