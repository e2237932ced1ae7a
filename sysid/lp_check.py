"""LP check: continuous-time identification by linear programming, revealing the true order (paper 003).

Model (paper 003, eq 1), coefficients listed highest derivative first as the paper writes them::

    a_p y^(p) + ... + a_1 y' + a_0 y = b_0 u + b_1 u' + ... + b_q u^(q) + e

``b_0`` is fixed (the normalisation; the paper's example uses 10). The equation is integrated p times from
rest (eqs 4, 9) -- or, for long records, passed through the state-variable filter ``(lambda/(s+lambda))^p``
(see :mod:`sysid.integral_filters`) -- and ``sum_k |e_k|`` is minimised as a linear program (eq 3) with
HiGHS on the dual (:mod:`sysid.lad`). Theorem 1: when the assumed orders (p, q) exceed the true (n, r), the
optimum has ``a_p = ... = a_(n+1) = 0`` and ``b_q = ... = b_(r+1) = 0``; so one over-parameterised solve
reveals the order, and a re-solve at that order refines the parameters.

Zero test. Trailing terms (``a_p, a_(p-1), ...`` and ``b_q, b_(q-1), ...``) are zero by these rules:

1. *Size* (the paper's "|c| <= tol max|c|", made unit-free): a term is negligible in the equation,
   ``|c_k| * size(column_k) <= zero_tol * max_l |c_l| * size(column_l)`` over all terms (``b_0``'s
   included), size being the mean absolute value (the L1 norm the fit minimises, per row). Raw
   coefficients scale like ``omega^-i``, so a raw test would call a real ``a_2`` of a 10 Hz system zero;
   both agree when the columns have equal size. ``relative_magnitude`` lists these ratios.
2. *The fit without them is as good* (Theorem 1 read on the objective). Re-solve without the trailing
   terms on the same equation rows; they are zero when the L1 objective at most doubles
   (``rise <= NOISE_SHARE`` = 1.0 of the over-parameterised objective) and rises by at most
   ``TERM_SHARE`` (5 %) of the largest term -- or by at most ``INTEGRATION_FLOOR`` (1e-4) of the largest
   term whatever the ratio (noise-free records, where the extra terms fit the integration error). With
   both p > n and q > r a noise-free record has a family of exact solutions ``A F, B F`` and rule 1 sees
   no zero; the objective ratio does: the true order's rise stays under 0.4 of the objective at 0-10 %
   noise (2 noise-free, under the floor), one term less raises it 3.7 to 3e4 times.
   Rule 2 steps down from rule 1's order -- a-side, then each input's b-side, again while any moves,
   never to ``r > n`` -- solving one LP per candidate; ``order_tests`` lists them.
3. *The refit is sound*: an unstable refit, one that does not simulate, or one with a near-cancelling
   pole-zero pair is replaced by the lower proper order of least objective whose refit is sound, with a
   warning. See docs/lp_check.md for the figures and the alternatives rejected.

``domain="discrete"``: L1 ARX ``y_k + a_1 y_(k-1) + ... + a_p y_(k-p) = b_0 u_k + ... + b_q u_(k-q) + e_k``
on the samples (robust to outliers), with the same zero test and order detection (rule 2's candidates are
fitted on the over-parameterised fit's rows, ``k >= max(p, q)``, so the objectives compare; the refit then
uses every row its lags allow). There ``a = [1, a_1..a_p]``
and ``b = [b_0..b_q]`` (DESIGN.md's discrete convention; ``b0`` is estimated, the normalisation is a_0 = 1).
"""

from __future__ import annotations

import dataclasses
import itertools
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy import signal
from scipy.linalg import expm, schur

from sysid._jsonable import jsonable
from sysid._validation import boolean, choice, integer, number, signal_2d, varying
from sysid._validation import signal as signal_
from sysid.arx import regressor_matrix, simulation_fit_percent
from sysid.integral_filters import (
    INTEGRATION_RULES,
    cascade,
    default_bandwidth_hz,
    filtered_derivatives,
    initial_condition_columns,
)
from sysid.lad import lad, lad_lower_bound
from sysid.modes import Mode, modes_from_poles

__all__ = [
    "AUTO_INTEGRAL_MAX_SAMPLES",
    "MAX_ORDER",
    "LpCheckResult",
    "LpRefit",
    "lp_check",
    "required_samples",
]

FILTERS = ("auto", "integral", "svf")
# "auto" integrates plainly up to this many samples and filters above it: repeated integration of a
# record lets integration error and noise grow like t^p and its columns turn collinear (the paper's
# example has 25 samples; at 2 000 samples the plain integrals of a lightly damped system no longer show
# the zeros of Theorem 1).
AUTO_INTEGRAL_MAX_SAMPLES = 400
MAX_ORDER = 12
# Zero rule 2 (see the module docstring): trailing terms whose removal raises the L1 objective by at most
# zero_tol of the largest term *and* by at most this share of the over-parameterised fit's own objective
# are zero (the terms explain no more of the equation than noise-fitting does).
NOISE_SHARE = 1.0
# ... unless the rise is below this share of the largest term: the level of the spline rule's integration
# error on noise-free records, where the over-parameterised terms fit that error and the objective ratio
# says nothing (S2z noise-free: the true order's rise is ~1e-5 of the largest term but 1-2x the objective;
# a real term's is > 0.1). The paper's a_3, the smallest real term tested, rises by 6e-3.
INTEGRATION_FLOOR = 1e-4
# ... and never when the rise exceeds this share of the largest term (a model that fits poorly at every
# order -- e.g. the wrong sign constraints -- would otherwise step down to a static one). True orders rise
# by < 1 % at 10 % output noise and 4 % on the raw CascadedTanks record; one term less by > 14 %.
TERM_SHARE = 0.05
DETRENDS = ("auto", "mean", "initial", "none")
# detrend="initial" subtracts the mean of this many first samples (the level the record starts from).
INITIAL_SAMPLES = 5
# "auto" treats a record as starting at rest when |y[0]| is at most this share of max |y|.
AT_REST_SHARE = 0.01
# Warnings: a pole and a zero this close (relative to the larger magnitude) nearly cancel; a fit below
# this many percent is poor.
CANCEL_SHARE = 0.05
POOR_FIT_PERCENT = 50.0
# The SVF has one order more than p, so every term of the filtered equation, the top derivative a_p
# included, has relative degree >= 1: an output spike then leaves a smooth bump in each column, and the
# over-parameterised L1 fit gains nothing by tilting a(s) towards the filter's denominator (which would
# turn the spikes' equation error into single sparse rows at the price of a wrong model).
SVF_EXTRA_ORDER = 1


@dataclass(frozen=True)
class LpRefit:
    """The re-fit at the detected order (``LpCheckResult.refit``).

    Continuous domain: ``a`` = a_n .. a_0 (descending powers of s), ``b`` = b_0 .. b_r (ascending), the
    model ``B(s) / A(s)``; discrete domain (``dt`` set): ``a`` = 1, a_1 .. a_n and ``b`` = b_0 .. b_r in
    powers of ``z^-1``. :meth:`to_scipy` exports it, :meth:`step_response` / :meth:`impulse_response`
    simulate it (of the detrended signals: add ``LpCheckResult.offsets`` back for the record's levels).
    """

    a: np.ndarray
    b: np.ndarray
    objective: float
    poles: np.ndarray
    zeros: np.ndarray
    dc_gain: float
    modes: list[Mode]
    fit_percent: float
    stable: bool
    dt: float | None = None

    def to_scipy(self) -> signal.lti | signal.dlti | list[signal.lti]:
        """The model as a ``scipy.signal.lti`` (continuous) or ``scipy.signal.dlti`` (discrete, ``dt``)
        transfer function.

        Returns
        -------
        scipy.signal.lti or scipy.signal.dlti or list of scipy.signal.lti
            ``B(s) / A(s)`` (numerator in descending powers of s; one per input for several inputs), or
            ``B(z^-1) / A(z^-1)`` written in positive powers of ``z``.

        Raises
        ------
        ValueError
            For an improper continuous model (numerator degree above the denominator's) or ``a_n = 0``.
        """
        if self.dt is None:
            if isinstance(self.b, list):
                pairs = zip(self.b, self.zeros, strict=True)
                return [dataclasses.replace(self, b=b, zeros=z).to_scipy() for b, z in pairs]
            num = np.trim_zeros(self.b[::-1], "f")
            if self.a[0] == 0 or num.size > self.a.size:
                raise ValueError(
                    f"the model is improper (numerator degree {num.size - 1} > denominator degree "
                    f"{self.a.size - 1}, or a_n = 0): scipy.signal.lti cannot represent it"
                )
            return signal.lti(num if num.size else [0.0], self.a)
        L = max(self.a.size, self.b.size)
        num = np.concatenate([self.b, np.zeros(L - self.b.size)])
        den = np.concatenate([self.a, np.zeros(L - self.a.size)])
        return signal.dlti(num, den, dt=self.dt)

    def step_response(self, t: Any = None) -> tuple[np.ndarray, np.ndarray]:
        """Unit-step response from rest.

        Parameters
        ----------
        t : array_like or int, optional
            Continuous: the times (s; default: scipy's choice). Discrete: the number of samples (default
            100).

        Returns
        -------
        t, y : ndarray
        """
        sys = self.to_scipy()
        if self.dt is None:
            return _per_input(signal.step, sys, t)
        tk, (yk,) = signal.dstep(sys, n=100 if t is None else integer("t", t, minimum=1))
        return tk, yk[:, 0]

    def impulse_response(self, t: Any = None) -> tuple[np.ndarray, np.ndarray]:
        """Unit-impulse response from rest (discrete: the response to a unit pulse at k = 0).

        Parameters
        ----------
        t : array_like or int, optional
            As for :meth:`step_response`.

        Returns
        -------
        t, y : ndarray
        """
        sys = self.to_scipy()
        if self.dt is None:
            return _per_input(signal.impulse, sys, t)
        tk, (yk,) = signal.dimpulse(sys, n=100 if t is None else integer("t", t, minimum=1))
        return tk, yk[:, 0]

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready refit: coefficients, poles, zeros, modes, fit (NaN -> None)."""
        return jsonable(
            {
                "a": self.a,
                "b": self.b,
                "objective": self.objective,
                "poles": self.poles,
                "zeros": self.zeros,
                "dc_gain": self.dc_gain,
                "modes": self.modes,
                "fit_percent": self.fit_percent,
                "stable": self.stable,
            }
        )


def _per_input(response: Callable, sys: Any, t: Any) -> tuple[np.ndarray, np.ndarray]:
    """``scipy.signal.step``/``impulse`` of one lti, or of several on one time grid (columns)."""
    if not isinstance(sys, list):
        return response(sys, T=t)
    tt, first = response(sys[0], T=t)
    return tt, np.column_stack([first] + [response(si, T=tt)[1] for si in sys[1:]])


@dataclass(frozen=True)
class LpCheckResult:
    """Result of :func:`lp_check`. ``to_dict()`` gives the JSON document (contract names from issue 5).

    ``detrend`` is the rule applied ("auto" resolved), ``offsets`` the levels removed from u and y, and
    ``warnings`` what the caller should know before trusting the order (static or improper model,
    unstable refit, a near-cancelling pole-zero pair, a poor fit, offsets left in the record, an order
    that may be too low).

    The arrays for the service's curves are attributes outside ``to_dict``: ``time``, ``equation_error``
    (of the over-parameterised fit), ``measured_output``, ``simulated_output`` (the refit model's response
    to the same input -- ``scipy.signal.lsim``'s first-order hold, run by ``lfilter`` -- offsets put
    back, plus its estimated free response with ``initial_conditions="estimate"``; the
    over-parameterised model's when ``refit=False``), and
    ``coefficient_labels`` / ``coefficients_overparameterised`` / ``coefficients_refit`` (refit values
    at the same labels, 0 where the refit dropped the term).
    """

    domain: str
    a: np.ndarray
    b: np.ndarray
    objective: float
    detected_order: dict[str, int]
    order_too_low: bool
    refit: LpRefit | None
    p: int
    q: Any  # int, or one per input
    b0: Any  # float, or one per input (None: estimated)
    nonnegative: bool
    integration: str | None
    filter: str | None
    bandwidth_hz: float | None
    initial_conditions: str
    initial_condition_terms: np.ndarray | None
    zero_tol: float
    relative_magnitude: dict[str, np.ndarray]
    order_tests: list[dict[str, Any]]
    dt: float
    n_samples: int
    solver: dict[str, Any]
    detrend: str
    offsets: dict[str, float]
    warnings: tuple[str, ...]
    time: np.ndarray = field(repr=False, compare=False)
    equation_error: np.ndarray = field(repr=False, compare=False)
    measured_output: np.ndarray = field(repr=False, compare=False)
    simulated_output: np.ndarray = field(repr=False, compare=False)
    coefficient_labels: list[str] = field(repr=False, compare=False)
    coefficients_overparameterised: np.ndarray = field(repr=False, compare=False)
    coefficients_refit: np.ndarray = field(repr=False, compare=False)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready document (the curve arrays are left out; NaN -> None)."""
        return jsonable(
            {
                "domain": self.domain,
                "a": self.a,
                "b": self.b,
                "objective": self.objective,
                "detected_order": self.detected_order,
                "order_too_low": self.order_too_low,
                "refit": self.refit,
                "p": self.p,
                "q": self.q,
                "b0": self.b0,
                "nonnegative": self.nonnegative,
                "integration": self.integration,
                "filter": self.filter,
                "bandwidth_hz": self.bandwidth_hz,
                "initial_conditions": self.initial_conditions,
                "initial_condition_terms": self.initial_condition_terms,
                "zero_tol": self.zero_tol,
                "relative_magnitude": self.relative_magnitude,
                "order_tests": self.order_tests,
                "dt": self.dt,
                "n_samples": self.n_samples,
                "solver": self.solver,
                "detrend": self.detrend,
                "offsets": self.offsets,
                "warnings": list(self.warnings),
            }
        )


# --------------------------------------------------------------------------------------------------
# order detection (Theorem 1)


def _size(X: np.ndarray) -> np.ndarray:
    """Size of each column in the L1 norm the fit minimises (mean |x|): a column that outliers dominate
    (spikes pass the high-pass top derivative almost unfiltered) is not made to look large by them."""
    return np.mean(np.abs(X), axis=0)


def _top_order(rel_desc: np.ndarray, top: int, zero_tol: float, floor: int) -> int:
    """Highest index whose term is not zero, scanning down from ``top`` (rel_desc[0] is index ``top``)."""
    order = top
    for value in rel_desc:
        if order <= floor or value > zero_tol:
            break
        order -= 1
    return order


def _detect_order(
    over: Any, fit: Callable[[int, tuple[int, ...]], Any], p: int, q: tuple[int, ...], zero_tol: float,
    proper: bool, bound: Callable[[int, tuple[int, ...]], float] | None = None,
    tick: Callable[[int, tuple[int, ...]], None] | None = None,
) -> tuple[int, tuple[int, ...], list[dict[str, Any]], dict[tuple[int, tuple[int, ...]], Any]]:
    """Detected order (n, r) by the two zero rules (module docstring, "Zero test").

    ``over`` is the over-parameterised fit, ``fit(n, r)`` fits a candidate order on the same equation
    rows. Rule 1 (size) scans the over-parameterised coefficients; rule 2 (the fit without them is as
    good) then steps down further, a-side first, then b-side, and again while either moves. With
    ``proper`` (continuous domain) no candidate has ``r > n``: the a-side waits for the b-side, and a
    size-rule start with ``r > n`` is raised to ``n = r`` (an improper model is never detected when a
    proper one is as good). ``bound(n, r)``, when given, is a weak-duality lower bound on the candidate's
    L1 objective (:func:`sysid.lad.lad_lower_bound`): the rejection test is monotone in the objective, so
    a candidate whose bound already fails it is rejected without its LP -- the same decision.
    ``tick(n, r)`` is called as each candidate is judged (progress). Returns
    (n, r), the order tests (one per candidate judged) and the fits solved, by order.
    """
    n = _top_order(over.rel_a, p, zero_tol, floor=0)
    r = tuple(_top_order(rb[::-1], qi, zero_tol, floor=0) for rb, qi in zip(over.rel_b, q, strict=True))
    if proper:
        n = max(n, *r)
    fits: dict[tuple[int, tuple[int, ...]], Any] = {(p, q): over}
    tests: list[dict[str, Any]] = []
    s_over = float(over.objective)
    scale = float(over.rows) * float(over.largest_term)

    def judge(objective: float) -> tuple[bool, float, float]:
        rise = max(objective - s_over, 0.0)
        vs_term = rise / scale if scale > 0 else float("inf")
        vs_obj = rise / s_over if s_over > 0 else (0.0 if rise == 0 else float("inf"))
        ok = vs_term <= INTEGRATION_FLOOR or (vs_obj <= NOISE_SHARE and vs_term <= TERM_SHARE)
        return ok, vs_term, vs_obj

    def as_good(nc: int, rc: tuple[int, ...]) -> bool:
        if tick is not None:
            tick(nc, rc)
        low = None
        if (nc, rc) not in fits and bound is not None:
            low = float(bound(nc, rc))
            # a rounding margin: the bound decides only when it fails the test by more than 1e-9
            ok, vs_term, vs_obj = judge(low * (1.0 - 1e-9))
            if not ok:
                tests.append(_order_test(nc, rc, None, low, vs_term, vs_obj, ok))
                return False
        if (nc, rc) not in fits:
            fits[(nc, rc)] = fit(nc, rc)
        objective = float(fits[(nc, rc)].objective)
        ok, vs_term, vs_obj = judge(objective)
        tests.append(_order_test(nc, rc, objective, low, vs_term, vs_obj, ok))
        return ok

    def lower(rc: tuple[int, ...], i: int) -> tuple[int, ...]:
        return rc[:i] + (rc[i] - 1,) + rc[i + 1 :]

    moved, failed = True, set()
    while moved:
        moved = False
        while n > (max(r) if proper else 0) and (n - 1, r) not in failed:
            if not as_good(n - 1, r):
                failed.add((n - 1, r))
                break
            n, moved = n - 1, True
        for i in range(len(r)):
            while r[i] > 0 and (n, lower(r, i)) not in failed:
                if not as_good(n, lower(r, i)):
                    failed.add((n, lower(r, i)))
                    break
                r, moved = lower(r, i), True
    return n, r, tests, fits


def _order_test(
    n: int, r: tuple[int, ...], objective: float | None, lower_bound: float | None, vs_term: float,
    vs_obj: float, zero: bool,
) -> dict[str, Any]:
    """One ``order_tests`` entry. A candidate rejected by its weak-duality bound has ``objective`` None
    and its rises are lower bounds (from ``objective_lower_bound``); ``settled_by`` says which."""
    return {
        "n": n,
        "r": r[0] if len(r) == 1 else list(r),
        "objective": objective,
        "objective_lower_bound": lower_bound,
        "settled_by": "lp" if objective is not None else "duality_bound",
        "rise_vs_largest_term": vs_term,
        "rise_vs_objective": vs_obj,
        "zero": bool(zero),
    }


def _fit_percent(y: np.ndarray, y_sim: np.ndarray) -> float:
    if not np.all(np.isfinite(y_sim)):
        return float("nan")
    return simulation_fit_percent(y, y_sim)


# --------------------------------------------------------------------------------------------------
# continuous domain


@dataclass
class _CtData:
    Zu: list[np.ndarray]  # one cascade per input
    Zy: np.ndarray
    lam: float
    t: np.ndarray
    b0: tuple[float | None, ...]  # per input: fixed b_0, or None (estimated)
    ic: bool
    nonnegative: bool
    order: int


@dataclass
class _CtFit:
    a: np.ndarray  # a_n .. a_0 (physical)
    b: list[np.ndarray]  # per input: b_0 .. b_r (physical)
    gamma: np.ndarray | None
    objective: float
    equation_error: np.ndarray
    rel_a: np.ndarray  # a_n .. a_0
    rel_b: list[np.ndarray]  # per input: b_0 .. b_r
    P: int
    solver: dict[str, Any]
    largest_term: float  # mean |.| of the largest term (b_0's included): the zero test's reference
    rows: int  # equation rows of the fit


def _ct_data(
    u: np.ndarray,
    y: np.ndarray,
    dt: float,
    p: int,
    lam: float,
    integration: str,
    b0: Any,
    ic: bool,
    nonnegative: bool,
) -> _CtData:
    """Filter (or integrate) u and y once; every fit of orders <= p reuses the cascades."""
    # SVF order p + 1 (see SVF_EXTRA_ORDER); plain integration p times, as in the paper.
    order = p + SVF_EXTRA_ORDER if lam > 0 else p
    u2 = u.reshape(u.shape[0], -1)
    return _CtData(
        Zu=[cascade(u2[:, i], dt, order, lam, integration) for i in range(u2.shape[1])],
        Zy=cascade(y, dt, order, lam, integration),
        lam=lam,
        t=dt * np.arange(y.size),
        b0=tuple(b0) if isinstance(b0, tuple | list) else (b0,),
        ic=ic,
        nonnegative=nonnegative,
        order=order,
    )


def _ct_design(
    d: _CtData, n: int, r: Any, same_rows: bool = False
) -> tuple[np.ndarray, np.ndarray, np.ndarray, int, int]:
    """The LP's matrix for ``sum_{i<=n} a_i y^(i) = sum_k sum_{j<=r_k} b_kj u_k^(j)`` through the order-P
    filter (``r``: one order per input, or an int for one input).

    Returns ``X`` (columns ``a~_n .. a~_0``, then per input ``b~_1 .. b~_r`` -- from ``b~_0`` for an
    input whose b_0 is estimated -- then initial-condition terms), the target ``sum_k b_k0 u_k,f`` over
    the inputs with a fixed b_0, the non-negativity mask, the number of model columns and the order P.

    P is the filter (integration) order of the over-parameterised fit for the SVF -- keeping the filter
    and dropping only the zero terms: the refit then weights the equation error as the first fit did (at
    P = n the filter passes more output noise into the top derivative and the equation-error bias of a
    lightly damped system grows ten-fold) -- and ``max(n, r)`` for plain integration, as in the paper,
    unless ``same_rows``: the order tests integrate every candidate as often as the over-parameterised
    fit, so that their objectives compare (a once-integrated equation's errors are not a thrice-integrated
    one's).
    """
    lam = d.lam
    r = (r,) if isinstance(r, int) else tuple(r)
    top = max(n, *r, 1)
    P = d.order if lam > 0 or same_rows else top
    Dy = filtered_derivatives(d.Zy, lam, P, n)
    cols = [Dy[i] for i in range(n, -1, -1)]
    target = np.zeros(d.Zy.shape[1])
    for Zu, rk, b0 in zip(d.Zu, r, d.b0, strict=True):
        Du = filtered_derivatives(Zu, lam, P, rk)
        cols += [-Du[j] for j in range(0 if b0 is None else 1, rk + 1)]
        if b0 is not None:
            target += b0 * Du[0]
    n_model = len(cols)
    if d.ic:
        # A Y - B U = P_ic(s) with deg P_ic <= max(n, r) - 1; filtered by an order-P filter that is
        # spanned by the last max(n, r) of the P basis functions t^m e^(-lam t), m = P - max(n, r) .. P - 1.
        T = d.t[-1] if d.t[-1] > 0 else 1.0
        cols += list(-initial_condition_columns(d.t, lam, P, T)[P - top :])
    X = np.column_stack(cols)
    mask = np.zeros(X.shape[1], dtype=bool)
    mask[:n_model] = d.nonnegative
    return X, target, mask, n_model, P


def _lad(X: np.ndarray, target: np.ndarray, nonnegative: Any, n: int, r: int) -> Any:
    """:func:`sysid.lad.lad`, its solver failures named with the candidate orders."""
    try:
        return lad(X, target, nonnegative=nonnegative)
    except ValueError as exc:
        raise ValueError(f"LP check at orders (n={n}, r={r}): {exc}") from exc


def _fit_ct(d: _CtData, n: int, r: Any, same_rows: bool = False) -> _CtFit:
    """L1 fit of the filtered equation of orders (n, r) (see :func:`_ct_design`)."""
    lam = d.lam
    X, target, mask, n_model, P = _ct_design(d, n, r, same_rows)
    sol = _lad(X, target, mask, n, r)
    theta = sol.coef
    r = (r,) if isinstance(r, int) else tuple(r)
    # Scaled -> physical coefficients: a_i = a~_i / lambda^i, b_j = b~_j / lambda^j (lambda > 0).
    pw_a = np.arange(n, -1, -1)
    a = theta[: n + 1] / (lam**pw_a if lam > 0 else 1.0)
    terms = np.abs(theta[:n_model]) * _size(X[:, :n_model])
    # the fixed b_0 terms' sizes (the target's parts)
    fixed = [abs(b0) * float(np.mean(np.abs(filtered_derivatives(Zu, lam, P, 0)[0]))) if b0 is not None
             else None for Zu, b0 in zip(d.Zu, d.b0, strict=True)]
    ref = max(float(terms.max(initial=0.0)), *[f for f in fixed if f is not None]) or 1.0
    b, rel_b, k = [], [], n + 1
    for rk, b0, f in zip(r, d.b0, fixed, strict=True):
        j0 = 0 if b0 is None else 1
        pw_b = np.arange(j0, rk + 1)
        bk = theta[k : k + pw_b.size] / (lam**pw_b if lam > 0 else 1.0)
        rk_rel = terms[k : k + pw_b.size] / ref
        b.append(bk if b0 is None else np.concatenate([[b0], bk]))
        rel_b.append(rk_rel if b0 is None else np.concatenate([[f / ref], rk_rel]))
        k += pw_b.size
    gamma = theta[n_model:] if d.ic else None
    return _CtFit(
        a=a,
        b=b,
        gamma=gamma,
        objective=sol.objective,
        equation_error=-sol.residual,
        rel_a=terms[: n + 1] / ref,
        rel_b=rel_b,
        P=P,
        solver={"method": sol.method, "lp_rows": sol.lp_rows, "rounds": sol.rounds},
        largest_term=ref,
        rows=X.shape[0],
    )


def _free_response(fit: _CtFit, lam: float, t: np.ndarray) -> np.ndarray:
    """Output the estimated initial state contributes: the impulse response of ``P(s) / A(s)``.

    The initial-condition columns carry ``A Y - B U = P(s)``: with ``lam > 0``,
    ``P(s) = sum_m gamma_m lam^(m-P) (s+lam)^(P-1-m)``; with plain integration
    ``P(s) = sum_m gamma_m T^-m s^(P-1-m)``.
    """
    P = fit.P
    T = t[-1] if t[-1] > 0 else 1.0
    poly = np.zeros(P)
    m0 = P - fit.gamma.size
    for m, g in enumerate(fit.gamma, start=m0):
        if lam > 0:
            term = g * lam ** (m - P) * np.poly(-lam * np.ones(P - 1 - m))
        else:
            term = np.zeros(P - m)
            term[0] = g * T ** (-m)
        poly[P - term.size :] += term
    poly = np.trim_zeros(poly, "f")
    if poly.size == 0 or poly.size > fit.a.size - 1:  # nothing, or improper: no free response
        return np.zeros_like(t)
    _, h = signal.impulse((poly, fit.a), T=t)
    return h


def _simulate_foh(num: np.ndarray, den: np.ndarray, u: np.ndarray, dt: float) -> np.ndarray:
    """Response from rest of the proper ``num(s) / den(s)`` (descending powers) to the samples ``u``
    joined linearly: the first-order-hold discretisation that ``scipy.signal.lsim`` integrates, run by
    ``scipy.signal.lfilter`` instead of lsim's per-sample Python loop.

    The controllable state-space form is discretised exactly for a piecewise-linear input,
    ``x[k+1] = Ad x[k] + Bd0 u[k] + Bd1 u[k+1]`` (lsim's matrix exponential), and put in complex Schur
    form ``Ad = Z T Z^H`` (a unitary change of state): the triangular recursion is then one first-order
    ``lfilter`` per state, from the last up, each driven by the states already computed; this matches
    lsim to ~1e-13 relative up to order 12. ``scipy.signal.cont2discrete(..., method="foh")`` was not
    used: its discretisation differs from lsim's by 1e-6 to 2e-5 relative already at orders 2-4 (in
    state-space form too), and its transfer-function form run by one ``lfilter`` diverged at orders 8
    and 12 (the coefficients of poles clustered near z = 1).
    """
    A, B, C, D = signal.tf2ss(num, den)
    n = A.shape[0]
    if n == 0:
        return float(D[0, 0]) * u
    M = np.zeros((n + 2, n + 2))
    M[:n, :n] = A * dt
    M[:n, n] = B[:, 0] * dt
    M[n, n + 1] = 1.0
    E = expm(M)
    Bd1 = E[:n, n + 1]
    Bd0 = E[:n, n] - Bd1
    T, Z = schur(E[:n, :n], output="complex")
    g0, g1 = Z.conj().T @ Bd0, Z.conj().T @ Bd1
    W = np.zeros((n, u.size), dtype=complex)
    drive = np.zeros(u.size, dtype=complex)
    for i in range(n - 1, -1, -1):
        # w_i[k+1] = T_ii w_i[k] + drive_i[k], w_i[0] = 0
        drive[:-1] = g0[i] * u[:-1] + g1[i] * u[1:]
        for j in range(i + 1, n):
            drive[:-1] += T[i, j] * W[j, :-1]
        drive[-1] = 0.0
        W[i] = signal.lfilter([0.0, 1.0], [1.0, -T[i, i]], drive)
    return (C @ Z @ W).real[0] + float(D[0, 0]) * u


def _simulate_ct(fit: _CtFit, u: np.ndarray, t: np.ndarray, lam: float) -> np.ndarray:
    a = fit.a
    n, u2 = a.size - 1, u.reshape(u.shape[0], -1)
    if any(b.size - 1 > n for b in fit.b) or a[0] == 0 or not np.all(np.isfinite(a)):
        return np.full_like(t, np.nan)
    with np.errstate(all="ignore"):
        y_sim = np.zeros_like(t)
        for k, b in enumerate(fit.b):
            y_sim = y_sim + _simulate_foh(b[::-1], a, u2[:, k], t[1] - t[0])
        if fit.gamma is not None:
            y_sim = y_sim + _free_response(fit, lam, t)
    return np.asarray(y_sim, dtype=float)


def _refit_summary(
    fit: Any, poles: np.ndarray, zeros: Any, dc: Any, dt: float | None, stable: bool,
    y: np.ndarray, y_sim: np.ndarray, b: Any = None,
) -> LpRefit:
    """The refit's document part; ``dt=None`` for s-plane poles (continuous domain)."""
    return LpRefit(
        a=fit.a,
        b=fit.b if b is None else b,
        objective=fit.objective,
        poles=poles,
        zeros=zeros,
        dc_gain=dc,
        modes=modes_from_poles(poles, dt),
        fit_percent=_fit_percent(y, y_sim),
        stable=stable,
        dt=dt,
    )


def _refit_ct(
    fit: _CtFit, u: np.ndarray, y: np.ndarray, t: np.ndarray, lam: float
) -> tuple[LpRefit, np.ndarray]:
    a = fit.a
    poles = np.roots(a) if a.size > 1 and a[0] != 0 else np.array([], dtype=complex)
    zeros = [np.roots(b[::-1]) if b.size > 1 and b[-1] != 0 else np.array([], dtype=complex) for b in fit.b]
    dc = [float(b[0] / a[-1]) if a[-1] != 0 else float("inf") for b in fit.b]
    y_sim = _simulate_ct(fit, u, t, lam)
    stable = bool(poles.size == 0 or np.all(poles.real < 0))
    one = len(fit.b) == 1
    return (
        _refit_summary(
            fit, poles, zeros[0] if one else zeros, dc[0] if one else dc, None, stable, y, y_sim,
            b=fit.b[0] if one else fit.b,
        ),
        y_sim,
    )


# --------------------------------------------------------------------------------------------------
# discrete domain


@dataclass
class _DtFit:
    a: np.ndarray  # 1, a_1 .. a_n
    b: np.ndarray  # b_0 .. b_r
    objective: float
    equation_error: np.ndarray  # aligned with samples; NaN before the first usable row
    rel_a: np.ndarray  # a_n .. a_1 (descending, for the zero scan)
    rel_b: list[np.ndarray]  # [b_0 .. b_r] (one input)
    solver: dict[str, Any]
    largest_term: float
    rows: int


def _fit_dt(
    u: np.ndarray, y: np.ndarray, n: int, r: int, nonnegative: bool, first_row: int | None = None
) -> _DtFit:
    """L1 ARX fit of orders (n, r) on the rows ``k >= first_row`` (default ``max(n, r)``, the first row
    with every lag; the order tests fit every candidate on the over-parameterised fit's rows, so that
    their objectives compare)."""
    m = max(n, r) if first_row is None else max(n, r, first_row)
    N = y.size
    rows = slice(m, N)
    X = regressor_matrix(u, y, n, r + 1, 0, m)  # [-y(k-1) .. -y(k-n), u(k) .. u(k-r)]
    target = y[rows]
    sol = _lad(X, target, nonnegative, n, r)
    theta = sol.coef
    terms = np.abs(theta) * _size(X)
    ref = max(float(terms.max(initial=0.0)), float(_size(target[:, None])[0])) or 1.0
    rel = terms / ref
    e = np.full(N, np.nan)
    e[rows] = sol.residual
    return _DtFit(
        a=np.concatenate([[1.0], theta[:n]]),
        b=theta[n:],
        objective=sol.objective,
        equation_error=e,
        rel_a=rel[:n][::-1],
        rel_b=[rel[n:]],
        solver={"method": sol.method, "lp_rows": sol.lp_rows, "rounds": sol.rounds},
        largest_term=ref,
        rows=X.shape[0],
    )


def _refit_dt(fit: _DtFit, u: np.ndarray, y: np.ndarray, dt: float) -> tuple[LpRefit, np.ndarray]:
    a, b = fit.a, fit.b
    poles = np.roots(a) if a.size > 1 else np.array([], dtype=complex)
    zeros = np.roots(b) if b.size > 1 else np.array([], dtype=complex)
    sa = float(a.sum())
    dc = float(b.sum() / sa) if sa != 0 else float("inf")
    with np.errstate(all="ignore"):
        y_sim = signal.lfilter(b, a, u)
    stable = bool(poles.size == 0 or np.all(np.abs(poles) < 1))
    return _refit_summary(fit, poles, zeros, dc, dt, stable, y, y_sim), y_sim


# --------------------------------------------------------------------------------------------------


def required_samples(p: int, q: int, initial_conditions: str = "zero") -> int:
    """Fewest samples :func:`lp_check` accepts for orders (p, q): three rows per unknown, at least 8.

    Parameters
    ----------
    p, q : int
        Assumed orders.
    initial_conditions : {"zero", "estimate", "auto"}
        ``"estimate"`` adds p unknowns (``"auto"`` estimates them only where the record allows).

    Returns
    -------
    int
    """
    n_unknown = p + 1 + q + (p if initial_conditions == "estimate" else 0)
    return max(8, 3 * n_unknown)


def _filter_bandwidth(path: str, bandwidth_hz: Any, y: np.ndarray, dt: float) -> tuple[float | None, float]:
    """The SVF's bandwidth in Hz and ``lam = 2 pi bw`` (given or :func:`default_bandwidth_hz`);
    ``(None, 0.0)`` for plain integration, which takes no bandwidth."""
    if path != "svf":
        if bandwidth_hz is not None:
            raise ValueError(
                "bandwidth_hz applies to the state-variable filter only (filter='svf' or 'auto' "
                f"with more than {AUTO_INTEGRAL_MAX_SAMPLES} samples)"
            )
        return None, 0.0
    if bandwidth_hz is None:
        bw = default_bandwidth_hz(y, dt)
    else:  # below Nyquist
        bw = number("bandwidth_hz", bandwidth_hz, minimum=0, maximum=0.5 / dt, open_low=True, open_high=True)
    return bw, 2.0 * np.pi * bw


def _at_rest(y: np.ndarray) -> bool:
    return bool(abs(y[0]) <= AT_REST_SHARE * np.max(np.abs(y)))


def _offsets(
    U: np.ndarray, y: np.ndarray, detrend: str, estimate_ic: bool = False
) -> tuple[str, np.ndarray, float]:
    """The rule applied ("auto" resolved) and the levels it removes from the inputs (columns of ``U``)
    and y."""
    if detrend == "auto":
        head = slice(0, INITIAL_SAMPLES)
        chans = [*U.T, y]
        still = all(np.ptp(x[head]) <= AT_REST_SHARE * max(np.ptp(x), 1e-300) for x in chans)
        rest = _at_rest(y) or estimate_ic
        detrend = "none" if rest else ("initial" if still else "mean")
    if detrend == "none":
        return detrend, np.zeros(U.shape[1]), 0.0
    if detrend == "mean":
        return detrend, U.mean(axis=0), float(y.mean())
    return detrend, U[:INITIAL_SAMPLES].mean(axis=0), float(y[:INITIAL_SAMPLES].mean())


def _input_name(k: int, m: int) -> str:
    return "u" if m == 1 else f"input {k} of u"


def _order_text(n: int, r: tuple[int, ...]) -> str:
    return f"({n}, {r[0]})" if len(r) == 1 else f"(n={n}, r={list(r)})"


def _per_input_orders(q: Any, m: int) -> tuple[int, ...]:
    """``q`` as one order per input: an int (the same for every input) or a sequence of m."""
    if isinstance(q, list | tuple):
        if len(q) != m:
            raise ValueError(f"q must hold one order per input ({m}); got {len(q)}")
        return tuple(integer(f"q[{k}]", qk, minimum=0, maximum=MAX_ORDER) for k, qk in enumerate(q))
    return (integer("q", q, minimum=0, maximum=MAX_ORDER),) * m


def _per_input_b0(b0: Any, m: int, domain: str) -> tuple[float | None, ...]:
    """``b0`` as one fixed value (or None: estimated) per input. A number fixes the first input's b_0
    and leaves the others' free; a sequence gives each input's (at least one fixed)."""
    if isinstance(b0, list | tuple):
        if len(b0) != m:
            raise ValueError(f"b0 must hold one value (or null) per input ({m}); got {len(b0)}")
        vals = tuple(None if v is None else number(f"b0[{k}]", v) for k, v in enumerate(b0))
    else:
        vals = (number("b0", b0),) + (None,) * (m - 1)
    if domain == "continuous":
        if all(v is None for v in vals):
            raise ValueError("b0 must fix at least one input's b_0 (the normalisation); got only nulls")
        if any(v == 0 for v in vals):
            raise ValueError(f"b0 (the normalisation) must be non-zero in the continuous domain; got {b0}")
    return vals


def _near_cancelling(poles: np.ndarray, zeros: np.ndarray) -> list[tuple[complex, complex]]:
    """(pole, zero) pairs closer than CANCEL_SHARE of the larger magnitude."""
    pairs = []
    for z in zeros:
        if poles.size:
            pole = poles[np.argmin(np.abs(poles - z))]
            if abs(pole - z) <= CANCEL_SHARE * max(abs(pole), abs(z)):
                pairs.append((complex(pole), complex(z)))
    return pairs


def _cancelling(refit: LpRefit) -> list[tuple[complex, complex]]:
    """Near-cancelling pole-zero pairs (one input; with several a pole cancelled in one input's path
    may be another's)."""
    return [] if isinstance(refit.zeros, list) else _near_cancelling(refit.poles, refit.zeros)


def _sound(refit: LpRefit) -> bool:
    """A refit that can be the answer: stable, simulable, no near-cancelling pole-zero pair."""
    return refit.stable and np.isfinite(refit.fit_percent) and not _cancelling(refit)


def _sound_lower_order(
    data: _CtData, fits: dict[Any, Any], n: int, r: tuple[int, ...], u: np.ndarray, y: np.ndarray,
    t: np.ndarray, lam: float,
) -> tuple[tuple[int, tuple[int, ...]], Any, LpRefit, np.ndarray] | None:
    """Rule 3: when the refit at the detected (n, r) is not sound (:func:`_sound`), the lower proper
    order (n' <= n, r'_k <= min(r_k, n'), n' >= 1) with the least objective on the order tests' rows
    whose refit is sound; ``None`` if there is none."""
    cands = [
        (nc, rc)
        for nc in range(1, n + 1)
        for rc in itertools.product(*[range(min(rk, nc) + 1) for rk in r])
        if (nc, rc) != (n, r)
    ]
    for nc, rc in cands:
        if (nc, rc) not in fits:
            fits[(nc, rc)] = _fit_ct(data, nc, rc, same_rows=True)
    for nc, rc in sorted(cands, key=lambda c: float(fits[c].objective)):
        fit = fits[(nc, rc)] if lam > 0 else _fit_ct(data, nc, rc)
        ref, y_sim = _refit_ct(fit, u, y, t, lam)
        if _sound(ref):
            return (nc, rc), fit, ref, y_sim
    return None


def _warnings(
    refit: LpRefit, n: int, r: tuple[int, ...], too_low: bool, domain: str, detrend: str, path: str | None,
    initial_conditions: str, y: np.ndarray, y_raw: np.ndarray, refitted: bool,
) -> list[str]:
    """What the caller should know before trusting the detected order and the model."""
    what = "refit" if refitted else "over-parameterised model"
    notes = []
    if too_low:
        notes.append(
            "the highest assumed term is not zero: the true order may be higher than assumed; raise p "
            "and q (keeping q <= p) and run again"
        )
    if n == 0:
        notes.append("the detected model is static (n = 0): no dynamics were found at these settings")
    elif domain == "continuous" and max(r) > n:
        notes.append(f"the detected model is improper (r = {r} > n = {n}): it cannot be simulated")
    if not refit.stable:
        notes.append(f"the {what} is unstable (poles {_fmt(refit.poles[refit.poles.real >= 0])})")
    for pole, zero in _cancelling(refit):
        notes.append(
            f"the {what} has a near-cancelling pole-zero pair (pole {_fmt([pole])}, zero {_fmt([zero])}): "
            "its order is likely too high"
        )
    fit = refit.fit_percent
    if not np.isfinite(fit):
        notes.append(f"the {what}'s simulation diverges or cannot be computed: fit_percent is null")
    elif fit < POOR_FIT_PERCENT:
        notes.append(f"the {what} fits poorly ({fit:.1f} % simulation fit)")
    if detrend == "none" and not _at_rest(y_raw):
        notes.append(
            f"the record does not start at rest (y[0] = {y_raw[0]:.4g}, mean {y_raw.mean():.4g}) and "
            "detrend='none': offsets become dynamics; use detrend='mean' or 'initial'"
        )
    elif path == "integral" and initial_conditions == "zero" and not _at_rest(y):
        notes.append(
            f"after detrend={detrend!r} the record does not start at rest (y[0] - offset = {y[0]:.4g}), "
            "which plain integration from t = 0 assumes: consider detrend='initial' or "
            "initial_conditions='estimate'"
        )
    return notes


def _fmt(values: Any) -> str:
    return ", ".join(f"{complex(v).real:.4g}{complex(v).imag:+.4g}j" for v in values)


def _counted(report: Callable[[float, str], None], most: int) -> Callable[[int, tuple[int, ...]], None]:
    """``tick(n, r)``: reports progress (0.35..0.8 over ``most``) as each order candidate is judged."""
    judged = 0

    def tick(nc: int, rc: tuple[int, ...]) -> None:
        nonlocal judged
        judged += 1
        shown = rc[0] if len(rc) == 1 else list(rc)
        report(0.35 + 0.45 * min(judged / most, 1.0), f"testing order n={nc}, r={shown}")

    return tick


def lp_check(
    u: Any,
    y: Any,
    *,
    dt: float,
    p: int,
    q: int,
    b0: float = 1.0,
    nonnegative: bool = False,
    integration: str = "spline",
    initial_conditions: str = "auto",
    zero_tol: float = 0.01,
    refit: bool = True,
    domain: str = "continuous",
    filter: str = "auto",
    bandwidth_hz: float | None = None,
    detrend: str = "auto",
    progress: Callable[[float, str], None] | None = None,
) -> LpCheckResult:
    """Identify a continuous-time (or discrete ARX) model by L1 linear programming and detect its order.

    Parameters
    ----------
    u : array_like, shape (N,) or (N, m)
        Input samples at ``t = 0, dt, 2 dt, ...``; one column per input (several: continuous domain).
    y : array_like, shape (N,)
        Output samples.
    dt : float
        Sample time in seconds.
    p : int
        Assumed denominator order (highest y derivative, or ARX output lags).
    q : int or sequence of int
        Assumed numerator order (highest u derivative, or input lags): one for every input or one per
        input. Continuous: ``q <= p``. Over-parameterise both to let the step-down find the true order.
    b0 : float or sequence of (float or None)
        Continuous domain: the fixed normalisation coefficient of u (paper 003 fixes b_0; its example uses
        10). With several inputs a number fixes the first input's b_0 (the others are estimated); a
        sequence gives one per input, ``None`` for an estimated one (at least one fixed). Not used in the
        discrete domain, whose normalisation is a_0 = 1.
    nonnegative : bool
        Constrain the model coefficients to ``>= 0`` (the paper's standard form, eq 5). Default: free signs.
    integration : {"spline", "trapezoid"}
        Rule for integrating/filtering between samples: exact integration of the not-a-knot cubic spline
        through the samples (``O(h^4)``, default) or of the linear interpolant (the trapezoid rule).
    initial_conditions : {"zero", "estimate"}
        ``"estimate"`` adds free columns for the terms unknown initial states contribute to the
        p-times integrated (filtered) equation, for records that do not start at rest.
    zero_tol : float
        Trailing terms whose relative magnitude is ``<= zero_tol`` count as zero (rule 1, the start of
        the step-down; rule 2 then tests the objective, see the module docstring, "Zero test").
    refit : bool
        Solve again at the detected order (``result.refit``).
    domain : {"continuous", "discrete"}
        Continuous-time integral equation, or L1 ARX on the samples.
    filter : {"auto", "integral", "svf"}
        ``"integral"``: integrate p times from t = 0 (paper 003). ``"svf"``: the state-variable filter
        ``(lambda/(s+lambda))^p``, stable on long records. ``"auto"``: integral up to 400 samples, else SVF.
    bandwidth_hz : float, optional
        SVF cut-off ``lambda / 2 pi`` in Hz. Default: twice the frequency below which 99 % of the output's
        power lies (see :func:`sysid.integral_filters.default_bandwidth_hz`).
    detrend : {"auto", "mean", "initial", "none"}
        Levels removed from u and y before fitting, so that offsets do not become dynamics: ``"mean"``,
        ``"initial"`` (the mean of the first 5 samples: a record that starts in a steady state then
        starts at rest), or ``"none"``. ``"auto"`` (default): ``"none"`` when the record starts at rest
        (``|y[0]| <= 1 %`` of ``max |y|``, as a step response from rest does) or with
        ``initial_conditions="estimate"`` (the free response is modelled), else ``"initial"`` when u
        and y hold still over the first 5 samples, else ``"mean"``. The model is of the detrended
        signals; ``simulated_output`` and ``offsets`` put the levels back.

    progress : callable, optional
        ``progress(fraction, stage)`` at each stage (filtering, the over-parameterised LP, each order
        test, the refit); an exception it raises (e.g. a cancel) stops the check.
    Returns
    -------
    LpCheckResult
        Over-parameterised coefficients, detected order, the refit, and the arrays for the curves.
        ``order_tests`` lists rule 2's candidates: ``n``, ``r``, ``objective``, ``rise_vs_largest_term``,
        ``rise_vs_objective`` and ``zero`` (accepted).
        ``order_too_low`` is set when the detected order reaches the assumed one (``n = p``, or
        ``r = q >= 1`` for an input): the data cannot confirm that no higher term is needed; raise p and
        q and run again. With ``q = 0`` the numerator order is not tested. ``detected_order["r"]`` is a
        list with several inputs. ``warnings`` says what to check before trusting the result.

    Raises
    ------
    ValueError
        For bad input (shapes, non-finite samples, orders, option names, too few samples, flat output),
        and when HiGHS cannot solve a linear program (the message names the orders and HiGHS' status).
    """
    U = signal_2d("u", u)
    y = signal_("y", y)
    if y.size != U.shape[0]:
        raise ValueError(f"y must have as many samples as u ({U.shape[0]}); got {y.size}")
    m = U.shape[1]
    dt = number("dt", dt, minimum=0, open_low=True)
    domain = choice("domain", domain, ("continuous", "discrete"))
    if domain == "discrete" and m > 1:
        raise ValueError(f"the discrete domain takes one input; got {m} (use domain='continuous')")
    p = integer("p", p, minimum=1, maximum=MAX_ORDER)
    qs = _per_input_orders(q, m)
    if domain == "continuous" and max(qs) > p:
        raise ValueError(
            f"q must not exceed p in the continuous domain (got p={p}, q={q}): "
            "the integrated equation would need derivatives of u"
        )
    integration = choice("integration", integration, INTEGRATION_RULES)
    initial_conditions = choice("initial_conditions", initial_conditions, ("auto", "zero", "estimate"))
    filter = choice("filter", filter, FILTERS)
    detrend = choice("detrend", detrend, DETRENDS)
    nonnegative = boolean("nonnegative", nonnegative)
    refit = boolean("refit", refit)
    zero_tol = number("zero_tol", zero_tol, minimum=0, maximum=1, open_high=True)
    b0s = _per_input_b0(b0, m, domain)
    N = y.size
    need = required_samples(p, sum(qs) + m - 1, initial_conditions)
    if need > N:
        raise ValueError(f"{N} samples are too few for p={p}, q={q}: need at least {need}")
    varying("y", y)
    for k in range(m):
        if not np.any(U[:, k]):
            raise ValueError(f"{_input_name(k, m)} is zero everywhere: the input does not excite the system")
    t = dt * np.arange(N)
    y_raw = y
    fallback_from = None
    detrend, u_off, y_off = _offsets(U, y, detrend, initial_conditions == "estimate")
    U, y = U - u_off, y - y_off
    path = None
    if domain == "continuous":
        path = filter if filter != "auto" else ("integral" if N <= AUTO_INTEGRAL_MAX_SAMPLES else "svf")
    if initial_conditions == "auto":
        # plain integration from t = 0 needs the initial state; the SVF forgets it within its memory
        free = path == "integral" and not _at_rest(y) and required_samples(p, sum(qs), "estimate") <= N
        initial_conditions = "estimate" if free else "zero"
    for k in range(m):
        if not np.any(U[:, k]):
            raise ValueError(
                f"{_input_name(k, m)} is zero after detrend={detrend!r}: the input does not excite the system"
            )

    report = progress or (lambda fraction, stage: None)
    tick = _counted(report, p + sum(qs) + 1 + m)  # p + sum(q) steps down, one failed try per side
    if domain == "discrete":
        u1 = U[:, 0]
        report(0.2, f"solving the over-parameterised LP (p={p}, q={q})")
        over = _fit_dt(u1, y, p, qs[0], nonnegative)
        m_over = max(p, qs[0])
        n, r, tests, _ = _detect_order(
            over, lambda nc, rc: _fit_dt(u1, y, nc, rc[0], nonnegative, first_row=m_over), p, qs,
            zero_tol, proper=False, tick=tick,
            bound=lambda nc, rc: lad_lower_bound(
                regressor_matrix(u1, y, nc, rc[0] + 1, 0, m_over), y[m_over:]
            ),
        )
        too_low = bool(n == p or r[0] == qs[0])
        report(0.85, f"refitting at the detected order {_order_text(n, r)}")
        # the refit on every row its lags allow (the order tests used the over-parameterised rows)
        fit_final = _fit_dt(u1, y, n, r[0], nonnegative) if refit else over
        ref_obj, y_sim = _refit_dt(fit_final, u1, y, dt)
        labels = [f"a{i}" for i in range(0, p + 1)] + [f"b{j}" for j in range(qs[0] + 1)]
        a_slot = slice(0, fit_final.a.size)  # labels a0 .. ap: the refit's a fills the first slots
        integration_used, bw, ic_terms = None, None, None
        relative_a = np.concatenate([[1.0], over.rel_a[::-1]])
        over_b, final_b = [over.b], [fit_final.b]
    else:
        bw, lam = _filter_bandwidth(path, bandwidth_hz, y, dt)
        report(0.1, f"filtering the record ({path})")
        data = _ct_data(U, y, dt, p, lam, integration, b0s, initial_conditions == "estimate", nonnegative)
        report(0.2, f"solving the over-parameterised LP (p={p}, q={q})")
        over = _fit_ct(data, p, qs)
        n, r, tests, fits = _detect_order(
            over, lambda nc, rc: _fit_ct(data, nc, rc, same_rows=True), p, qs, zero_tol, proper=True,
            tick=tick, bound=lambda nc, rc: lad_lower_bound(*_ct_design(data, nc, rc, same_rows=True)[:2]),
        )
        too_low = bool(n == p or any(qk > 0 and rk == qk for rk, qk in zip(r, qs, strict=True)))
        report(0.85, f"refitting at the detected order {_order_text(n, r)}")
        # the refit: the order test's fit for the SVF; integrated max(n, r) times (the paper) otherwise
        reuse = fits.get((n, r)) if lam > 0 else (over if (n, r) == (p, qs) else None)
        fit_final = (reuse or _fit_ct(data, n, r)) if refit else over
        ref_obj, y_sim = _refit_ct(fit_final, U, y, t, lam)
        if refit and n > 0 and not _sound(ref_obj):
            fallback = _sound_lower_order(data, fits, n, r, U, y, t, lam)
            if fallback is not None:
                fallback_from = _order_text(n, r)
                (n, r), fit_final, ref_obj, y_sim = fallback
        b_labels = [
            f"b{j}" if m == 1 else f"u{k}.b{j}" for k, qk in enumerate(qs) for j in range(qk + 1)
        ]
        labels = [f"a{i}" for i in range(p, -1, -1)] + b_labels
        a_slot = slice(p + 1 - fit_final.a.size, p + 1)  # labels ap .. a0: the refit's a fills the last
        integration_used, ic_terms = integration, over.gamma
        relative_a = over.rel_a
        over_b, final_b = over.b, fit_final.b

    notes = _warnings(
        ref_obj, n, r, too_low, domain, detrend, path, initial_conditions, y, y_raw, refit
    )
    if fallback_from is not None:
        notes.insert(
            0,
            f"the refit at the order the objective test found, (n, r) = {fallback_from}, is unstable or "
            f"has a near-cancelling pole-zero pair; the best-fitting sound lower order "
            f"{_order_text(n, r)} is reported (the data do not support the higher one)",
        )
    one = m == 1
    over_vec = np.concatenate([over.a, *over_b])
    ref_vec = np.zeros_like(over_vec)
    ref_vec[a_slot] = fit_final.a
    at = p + 1
    for qk, bk in zip(qs, final_b, strict=True):
        ref_vec[at : at + bk.size] = bk
        at += qk + 1
    return LpCheckResult(
        domain=domain,
        a=over.a,
        b=over_b[0] if one else over_b,
        objective=over.objective,
        detected_order={"n": int(n), "r": int(r[0]) if one else [int(x) for x in r]},
        order_too_low=too_low,
        refit=ref_obj if refit else None,
        p=p,
        q=qs[0] if one else list(qs),
        b0=b0s[0] if one else list(b0s),
        nonnegative=nonnegative,
        integration=integration_used,
        filter=path,
        bandwidth_hz=bw,
        initial_conditions=initial_conditions,
        initial_condition_terms=ic_terms,
        zero_tol=zero_tol,
        relative_magnitude={"a": relative_a, "b": over.rel_b[0] if one else over.rel_b},
        order_tests=tests,
        dt=dt,
        n_samples=N,
        solver=over.solver,
        detrend=detrend,
        offsets={"u": float(u_off[0]) if one else [float(x) for x in u_off], "y": float(y_off)},
        warnings=tuple(notes),
        time=t,
        equation_error=over.equation_error,
        measured_output=y_raw,
        simulated_output=y_sim + y_off,
        coefficient_labels=labels,
        coefficients_overparameterised=over_vec,
        coefficients_refit=ref_vec,
    )
