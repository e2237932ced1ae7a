"""Benchmark of the LP check's L1 solve: shipped dual (HiGHS) vs the primal LP, cvxpy norm1 and QuantReg.

Run with one BLAS thread (the machine is shared):

    OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/lp_check.py            # N = 1e3, 1e4, 1e5
    OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/lp_check.py 1000 10000

Problem: a 4th-order continuous system (two lightly damped modes, two zeros) driven by a band-limited
random input, 1 % output noise, fitted with p = 6, q = 3 (10 free coefficients). All the solvers get
the *same* LP matrix (the state-variable-filtered equation that ``sysid.lp_check`` builds), so the
timings compare solvers, and the optimal objectives are printed to show that they agree. The row
"lp_check (whole)" is the full library call: filtering, the over-parameterised solve, the order
detection (rejected candidates settled by a weak-duality bound), the refit and its simulation.

Targets (issues 5 and 13): the whole call >= 20x faster than the primal at 1e4 and faster than cvxpy,
the whole 1e5 call under 1.5 s; a summary line per size prints those ratios (wall and CPU time, medians
of the same run: the CPU figures are the ones to trust on a loaded machine). The primal is skipped above
2e4 (its simplex takes ~N iterations: minutes). Moonshot: the whole call within 2x of statsmodels'
QuantReg (IRLS to its default tolerance, not an exact optimum), timed when statsmodels is installed
(``pip install statsmodels``; it is in no extra).
"""

from __future__ import annotations

import sys
import time

import numpy as np
from scipy import signal

from sysid.integral_filters import default_bandwidth_hz
from sysid.lad import lad
from sysid.lp_check import _ct_data, _ct_design, lp_check

try:
    import cvxpy as cp
except ImportError:  # optional: pip install -e '.[bench]'
    cp = None
try:
    from statsmodels.regression.quantile_regression import QuantReg
except ImportError:  # optional, not in any extra
    QuantReg = None

P, Q, DT = 6, 3, 0.01
# (s^2 + 2 0.05 w1 s + w1^2)(s^2 + 2 0.1 w2 s + w2^2), w1 = 2 pi 1 Hz, w2 = 2 pi 3 Hz; zeros at -2, -20.
W1, W2 = 2 * np.pi * 1.0, 2 * np.pi * 3.0
A_TRUE = np.polymul([1, 2 * 0.05 * W1, W1**2], [1, 2 * 0.1 * W2, W2**2])
B_DESC = (W1**2 * W2**2 / 40.0) * np.array([1.0, 22.0, 40.0])  # b_2 s^2 + b_1 s + b_0 (DC gain 1)
B0 = float(B_DESC[-1])


def make_record(N: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    bb, aa = signal.butter(4, 6.0, fs=1 / DT)
    u = signal.lfilter(bb, aa, rng.standard_normal(N))
    u /= u.std()
    t = DT * np.arange(N)
    _, y, _ = signal.lsim((B_DESC, A_TRUE), u, t)
    return u, y + 0.01 * y.std() * rng.standard_normal(N)


def timed(fn, repeats: int, warm_up: bool = True) -> tuple[float, float, object]:
    """Median wall-clock and CPU seconds of ``repeats`` calls (after one warm-up call), and the output."""
    out = fn() if warm_up else None
    walls, cpus = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    return float(np.median(walls)), float(np.median(cpus)), out


def cvxpy_norm1(X: np.ndarray, r: np.ndarray) -> tuple[float, str]:
    """cvxpy's ``norm1`` LAD with its default solver: the objective and the solver's name."""
    theta = cp.Variable(X.shape[1])
    prob = cp.Problem(cp.Minimize(cp.norm1(r - X @ theta)))
    prob.solve()
    return float(np.abs(r - X @ theta.value).sum()), str(prob.solver_stats.solver_name)


def quantreg(X: np.ndarray, r: np.ndarray) -> float:
    """statsmodels' median regression (IRLS, default tolerances): the objective it reaches."""
    coef = QuantReg(r, X).fit(q=0.5).params
    return float(np.abs(r - X @ coef).sum())


def main(sizes: list[int]) -> None:
    cvx = cp.__version__ if cp else "not installed (skipped)"
    qr_txt = "installed" if QuantReg else "not installed (skipped)"
    print(f"LP check bench: p={P}, q={Q}, dt={DT}; cvxpy: {cvx}; statsmodels QuantReg: {qr_txt}")
    header = (
        f"{'N':>7}  {'method':<26} {'wall s':>8} {'cpu s':>8} {'runs':>4}  {'vs dual':>8}  "
        f"{'objective':>16}  note"
    )
    print(header)
    print("-" * len(header))
    for N in sizes:
        u, y = make_record(N)
        lam = 2 * np.pi * default_bandwidth_hz(y, DT)
        data = _ct_data(u, y, DT, P, lam, "spline", B0, False, False)
        X, r, _, _, _ = _ct_design(data, P, Q)
        reps = 5 if N <= 10_000 else 3
        t_dual, c_dual, sol = timed(lambda X=X, r=r: lad(X, r), reps)
        rows = [("shipped: dual HiGHS", t_dual, c_dual, reps, sol.objective,
                 f"{sol.method}, LP rows {sol.lp_rows}")]
        t_whole, c_whole, res = timed(lambda u=u, y=y: lp_check(u, y, dt=DT, p=P, q=Q, b0=B0), reps)
        by_bound = sum(t["settled_by"] == "duality_bound" for t in res.order_tests)
        rows.append(
            (
                "lp_check (whole call)",
                t_whole,
                c_whole,
                reps,
                res.objective,
                f"detected {res.detected_order}, refit fit {res.refit.fit_percent:.1f} %, "
                f"{len(res.order_tests)} order tests ({by_bound} by duality bound)",
            )
        )
        t_prim = c_prim = t_cvx = c_cvx = t_qr = c_qr = float("nan")
        if N <= 20_000:
            t_prim, c_prim, prim = timed(lambda X=X, r=r: lad(X, r, method="primal"), 1, warm_up=False)
            rel = abs(prim.objective - sol.objective) / sol.objective
            coef_diff = np.max(np.abs(prim.coef - sol.coef))
            rows.append(
                (
                    "primal linprog (highs)",
                    t_prim,
                    c_prim,
                    1,
                    prim.objective,
                    f"objective rel. diff vs dual {rel:.1e}, coef diff {coef_diff:.1e}",
                )
            )
        else:
            rows.append(("primal linprog (highs)", t_prim, c_prim, 0, float("nan"),
                         "skipped: ~N simplex iterations, minutes at 1e5"))
        if cp is not None:
            n_cvx = 2 if N <= 10_000 else 1
            t_cvx, c_cvx, (obj_c, solver) = timed(lambda X=X, r=r: cvxpy_norm1(X, r), n_cvx)
            rows.append(
                (
                    f"cvxpy norm1 ({solver})",
                    t_cvx,
                    c_cvx,
                    n_cvx,
                    obj_c,
                    f"rel. objective excess {(obj_c - sol.objective) / sol.objective:.1e}",
                )
            )
        else:
            rows.append(("cvxpy norm1", t_cvx, c_cvx, 0, float("nan"), "skipped: cvxpy not installed"))
        if QuantReg is not None:
            t_qr, c_qr, obj_q = timed(lambda X=X, r=r: quantreg(X, r), 2 if N <= 10_000 else 1)
            rows.append(("statsmodels QuantReg", t_qr, c_qr, 2 if N <= 10_000 else 1, obj_q,
                         f"rel. objective excess {(obj_q - sol.objective) / sol.objective:.1e}"))
        for name, t, c, n_runs, obj, note in rows:
            ratio = t / t_dual if np.isfinite(t) else float("nan")
            print(f"{N:>7}  {name:<26} {t:>8.4f} {c:>8.4f} {n_runs:>4}  {ratio:>7.1f}x  {obj:>16.9g}  {note}")
        print(
            f"{N:>7}  whole call: primal / whole {t_prim / t_whole:.1f}x wall, {c_prim / c_whole:.1f}x cpu "
            f"(target >= 20x at 1e4); cvxpy / whole {t_cvx / t_whole:.1f}x wall, {c_cvx / c_whole:.1f}x cpu "
            f"(target > 1x); whole {t_whole:.3f} s wall, {c_whole:.3f} s cpu (target < 1.5 s at 1e5); "
            f"QuantReg / whole {t_qr / t_whole:.1f}x wall, {c_qr / c_whole:.1f}x cpu (moonshot >= 0.5x)"
        )
        print()


if __name__ == "__main__":
    sizes = [int(float(a)) for a in sys.argv[1:]] or [1_000, 10_000, 100_000]
    main(sizes)
