"""Least absolute deviations (L1 regression) as a linear program, solved with HiGHS.

Problem: ``min_theta sum_k |r_k - x_k^T theta|`` with some coefficients optionally constrained ``>= 0``
(paper 003, eqs 3-5: the paper keeps every coefficient non-negative; signs are free by default here).

Two formulations:

- **primal** (eq 4 of paper 003): variables ``theta, e+, e- >= 0`` with ``X theta + e+ - e- = r``. It has
  one equality row *per sample*; HiGHS' simplex needs about N iterations, so its cost grows like N^2.
  Kept as the independent check and as the bench baseline.
- **dual** (the shipped path): ``max r^T d`` subject to ``X_free^T d = 0``, ``X_nonneg^T d <= 0`` and
  ``-1 <= d_k <= 1``. One row *per coefficient*, N bounded variables. By LP duality the optimal theta is
  minus the multipliers of those rows (``theta = -marginals``), and the two optimal objectives are equal.

For long records the dual is shrunk further, exactly, by *globbing* (Portnoy & Koenker 1997, "The
Gaussian hare and the Laplacian tortoise"): a cheap IRLS estimate ranks the rows by residual; the rows far
from the fit have a known residual sign s_k at the optimum, so their dual variables are fixed at
``d_k = s_k`` and move to the right-hand side (``X_mid^T d_mid = -X_glob^T s``). The reduced LP is solved,
and the KKT conditions of the *full* problem are checked: every globbed row must keep its sign (or be
zero). Rows that do not are moved back into the LP and it is solved again; the answer is the exact LAD
optimum, not an approximation.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import sparse
from scipy.optimize import linprog

from sysid._validation import choice, signal, signal_2d

__all__ = ["LadSolution", "lad", "lad_lower_bound"]

# Below this many rows the full dual LP is solved directly (it takes a few ms to ~0.1 s).
_GLOB_MIN_ROWS = 6000
# Above this many LP rows HiGHS interior point (with crossover: a vertex, exact duals) beats dual simplex.
_DS_MAX_ROWS = 8000


@dataclass(frozen=True)
class LadSolution:
    """Result of :func:`lad`.

    Attributes
    ----------
    coef : ndarray
        The optimal coefficients theta.
    objective : float
        ``sum |r - X theta|`` at the optimum.
    residual : ndarray
        ``r - X theta``.
    method : str
        ``"dual"``, ``"dual+glob"`` (dual with row globbing) or ``"primal"``.
    lp_rows : int
        Number of sample rows (dual variables, or primal rows) in the last LP solved.
    rounds : int
        LPs solved (1 unless globbing had to move rows back).
    """

    coef: np.ndarray
    objective: float
    residual: np.ndarray
    method: str
    lp_rows: int
    rounds: int


def _nonneg_mask(nonnegative: bool | np.ndarray, k: int) -> np.ndarray:
    mask = np.asarray(nonnegative, dtype=bool)
    if mask.ndim == 0:
        mask = np.full(k, bool(mask))
    if mask.shape != (k,):
        raise ValueError(f"nonnegative must be a bool or a mask of {k} entries, got shape {mask.shape}")
    return mask


def _check_status(res, what: str) -> None:
    """A ``ValueError`` naming HiGHS' status: the LAD LP is always feasible and bounded in exact
    arithmetic, so a failure means the regressor columns are numerically (near-)collinear."""
    if res.status != 0:
        raise ValueError(
            f"HiGHS could not solve the {what} LAD linear program (status {res.status}: {res.message}); "
            "the regressor columns are numerically (near-)collinear or badly scaled"
        )


def _solve_dual(
    Xs: np.ndarray, r: np.ndarray, mask: np.ndarray, rhs: np.ndarray, method: str, *, may_fail: bool = False
) -> np.ndarray | None:
    """Dual LAD LP on the rows of ``Xs`` (columns already scaled); returns theta (scaled).

    With ``may_fail`` an infeasible reduced (globbed) LP returns ``None``: the globbed signs were wrong.
    """
    free = ~mask
    A_eq = sparse.csc_array(Xs[:, free].T) if free.any() else None
    A_ub = sparse.csc_array(Xs[:, mask].T) if mask.any() else None
    res = linprog(
        -r,
        A_eq=A_eq,
        b_eq=rhs[free] if free.any() else None,
        A_ub=A_ub,
        b_ub=rhs[mask] if mask.any() else None,
        bounds=(-1.0, 1.0),
        method=method,
        options={"presolve": False},
    )
    if may_fail and res.status == 2:
        return None
    _check_status(res, "dual")
    theta = np.empty(Xs.shape[1])
    if free.any():
        theta[free] = -res.eqlin.marginals
    if mask.any():
        theta[mask] = -res.ineqlin.marginals
    return theta


def _irls(
    Xs: np.ndarray, r: np.ndarray, mask: np.ndarray, iterations: int = 25, rtol: float = 1e-4
) -> np.ndarray:
    """Approximate LAD by iteratively reweighted least squares (a start for globbing only).

    IRLS for L1 is a majorise-minimise scheme, so ``sum |e|`` does not increase; it stops once an
    iteration lowers it by less than ``rtol`` (relative). The start only ranks the rows for globbing, whose
    KKT check makes the answer exact however rough the start -- but a rough start costs extra LP rounds.
    With Gaussian-like errors least squares is already there (the first step gains ~1e-5, and each step
    costs ~4 ms per 1e5 rows); with outliers the steps keep gaining more than 1e-4 and the loop runs on
    (a looser 1e-3 cut it short there and doubled the LP: 3 rounds instead of 2 on 1e5 spiked rows).
    """
    theta = np.linalg.lstsq(Xs, r, rcond=None)[0]
    e = r - Xs @ theta
    scale = float(np.median(np.abs(e))) + 1e-300
    obj = float(np.abs(e).sum())
    for _ in range(iterations):
        w = 1.0 / np.maximum(np.abs(e), 1e-6 * scale)
        Xw = Xs * w[:, None]
        try:
            theta_new = np.linalg.solve(Xw.T @ Xs, Xw.T @ r)
        except np.linalg.LinAlgError:
            break
        e_new = r - Xs @ theta_new
        obj_new = float(np.abs(e_new).sum())
        if not obj_new <= obj:
            break
        theta, e = theta_new, e_new
        if obj - obj_new <= rtol * obj:
            break
        obj = obj_new
    theta[mask] = np.maximum(theta[mask], 0.0)
    return theta


def lad(
    X: np.ndarray,
    r: np.ndarray,
    *,
    nonnegative: bool | np.ndarray = False,
    method: str = "dual",
    glob: bool | None = None,
) -> LadSolution:
    """Least-absolute-deviations fit ``min sum |r - X theta|`` by linear programming (HiGHS).

    Parameters
    ----------
    X : ndarray, shape (N, k)
        Regressor matrix (one row per equation, e.g. per sample).
    r : ndarray, shape (N,)
        Right-hand side.
    nonnegative : bool or ndarray of bool, shape (k,)
        Constrain all (``True``) or the masked coefficients to be ``>= 0``; the others are free.
    method : {"dual", "primal"}
        ``"dual"`` (default): one LP row per coefficient, N bounded variables. ``"primal"``: the paper's
        standard form with one row per sample (slow for large N; kept as a check and a baseline).
    glob : bool or None
        Dual only: shrink the LP by row globbing (exact). ``None`` turns it on above 6000 rows.

    Returns
    -------
    LadSolution
        Coefficients, objective, residual and what ran.

    Raises
    ------
    ValueError
        For bad input, and when HiGHS cannot solve the LP (its status and message are named).
    """
    X = signal_2d("X", X)
    r = signal("r", r, n_samples=X.shape[0])
    N, k = X.shape
    if k > N:
        raise ValueError(f"LAD needs at least as many rows as coefficients ({N} < {k})")
    method = choice("method", method, ("dual", "primal"))
    mask = _nonneg_mask(nonnegative, k)
    # Column scaling to unit rms: the L1 objective is unchanged, theta_scaled = theta * scale. The
    # right-hand side is scaled to unit mean |r| (the objective by 1 / r_scale): HiGHS' tolerances are
    # absolute, and a thrice-integrated record of 800 s has |r| ~ 1e7 (dual simplex then stops with
    # "numerical difficulties").
    r_full = r
    r_scale = float(np.mean(np.abs(r))) or 1.0
    r = r / r_scale
    scale = np.sqrt(np.mean(X * X, axis=0)) / r_scale
    scale[scale == 0] = 1.0 / r_scale
    Xs = X / (scale * r_scale)

    if method == "primal":
        return _solution(X, r_full, _solve_primal(Xs, r, mask) / scale, "primal", N, 1)

    lp_method = "highs-ds" if N <= _DS_MAX_ROWS else "highs-ipm"
    if glob is None:
        glob = N > _GLOB_MIN_ROWS
    if not glob:
        return _solution(X, r_full, _solve_dual(Xs, r, mask, np.zeros(k), lp_method) / scale, "dual", N, 1)

    # Row globbing (Portnoy & Koenker 1997): keep the M rows nearest an IRLS fit in the LP.
    theta0 = _irls(Xs, r, mask)
    e0 = r - Xs @ theta0
    M = int(min(N, max(2000, np.ceil(2.0 * np.sqrt(k) * N ** (2.0 / 3.0)))))
    order = np.argsort(np.abs(e0))
    inside = np.zeros(N, dtype=bool)
    inside[order[:M]] = True
    s = np.sign(e0)
    rounds = 0
    while True:
        rounds += 1
        mid = np.flatnonzero(inside)
        out = ~inside
        rhs = -(Xs[out].T @ s[out]) if out.any() else np.zeros(k)
        method_now = "highs-ds" if mid.size <= _DS_MAX_ROWS else "highs-ipm"
        theta_s = _solve_dual(Xs[mid], r[mid], mask, rhs, method_now, may_fail=True)
        if theta_s is not None:
            e = r - Xs @ theta_s
            tol = 1e-9 * (np.abs(r).max() + 1.0)
            bad = out & (np.abs(e) > tol) & (np.sign(e) != s)
            if not bad.any():
                break
        if rounds >= 6:
            theta_s = _solve_dual(Xs, r, mask, np.zeros(k), lp_method)
            mid = np.arange(N)
            break
        if theta_s is None:
            # The globbed rows outweigh the band (its start was too far off): widen it.
            M = min(N, 2 * M)
            inside[order[:M]] = True
            continue
        if bad.sum() <= M // 4:
            inside |= bad  # a few sign errors: put them back into the LP
        else:
            # Many: re-centre the band on the LP's fit, which is much closer than the start.
            inside = np.zeros(N, dtype=bool)
            inside[np.argsort(np.abs(e))[:M]] = True
            s = np.sign(e)
    return _solution(X, r_full, theta_s / scale, "dual+glob", int(mid.size), rounds)


def lad_lower_bound(X: np.ndarray, r: np.ndarray) -> float:
    """A lower bound on ``min_theta sum |r - X theta|`` by weak duality, without solving an LP.

    Any ``d`` with ``X^T d = 0`` and ``|d_k| <= 1`` is feasible for the dual LP, and then
    ``sum |r - X theta| >= d^T (r - X theta) = d^T r`` for every theta. The ``d`` used is the sign pattern
    of the least-squares residual projected onto the null space of ``X^T`` (one thin QR) and scaled to
    ``max |d_k| = 1``. The bound also holds with ``theta`` constrained (e.g. non-negative: the constrained
    minimum is higher). On the LP check's rejected order candidates it is 0.76-0.96 of the optimum.

    Parameters
    ----------
    X : ndarray, shape (N, k)
        Regressor matrix.
    r : ndarray, shape (N,)
        Right-hand side.

    Returns
    -------
    float
        ``d^T r``, at most the LAD optimum (up to rounding: the projection is applied twice, so
        ``X^T d`` is zero to machine precision); 0 when the least-squares fit is exact.
    """
    X = signal_2d("X", X)
    r = signal("r", r, n_samples=X.shape[0])
    scale = np.sqrt(np.mean(X * X, axis=0))
    scale[scale == 0] = 1.0
    Q = np.linalg.qr(X / scale)[0]
    e = r - Q @ (Q.T @ r)
    d = np.sign(e)
    for _ in range(2):
        d -= Q @ (Q.T @ d)
    top = float(np.abs(d).max(initial=0.0))
    if top == 0.0:
        return 0.0
    return max(float(r @ d) / top, 0.0)


def _solution(
    X: np.ndarray, r: np.ndarray, theta: np.ndarray, method: str, lp_rows: int, rounds: int
) -> LadSolution:
    """The ``LadSolution`` of coefficients ``theta`` (unscaled): residual and objective on the data."""
    e = r - X @ theta
    return LadSolution(theta, float(np.abs(e).sum()), e, method, lp_rows, rounds)


def _solve_primal(Xs: np.ndarray, r: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Paper 003 eq 4 with free or non-negative theta: ``[X | I | -I] [theta; e+; e-] = r``."""
    N, k = Xs.shape
    eye = sparse.identity(N, format="csc")
    A_eq = sparse.hstack([sparse.csc_array(Xs), eye, -eye], format="csc")
    c = np.concatenate([np.zeros(k), np.ones(2 * N)])
    bounds = [(0.0, None) if m else (None, None) for m in mask] + [(0.0, None)] * (2 * N)
    res = linprog(c, A_eq=A_eq, b_eq=r, bounds=bounds, method="highs")
    _check_status(res, "primal")
    return res.x[:k]
