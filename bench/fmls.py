"""FMLS bench (paper 001): speed against direct MSLS, LS and COR-LS, and the paper's Figure 1-2 trends.

Run: ``OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/fmls.py`` (about a minute). ``--quick`` runs fewer
repeats and Monte Carlo runs.

1. Timing at N = 450, 1e4, 1e6 for n = m = 1, 2, 3 (median of repeated calls after a warm-up, the
   methods interleaved round by round so that they share the machine's load; one process, one BLAS
   thread; the warm-up also loads or compiles the numba kernel). FMLS is timed with
   and without the residual vector ``eps = C (A y - B u)`` (its noise model C and white loss come from
   the correlation sums either way); MSLS with and without its direct noise-model fit and residuals.
   Target: FMLS <= 1/5 of MSLS time at 1e4 and 1e6. ``peak`` is the tracemalloc peak of one call in
   units of N float64 values: FMLS never builds an N x (m+n) matrix, MSLS does.
2. Accuracy (median relative error ``||theta_hat - theta|| / ||theta||`` over Monte Carlo runs) on the
   paper's example for LS, COR-LS, MSLS, FMLS (exact sums) and FMLS with the eq-12 closed form forced
   (the paper's approximation when the record is not whole m-sequence periods), and FMLS followed by one
   prewhitened LS step (``refine=1``) and the white-loss minimiser (``refine="pem"``, what the FMLS order
   sweep uses): against the noise/signal ratio at N = 450 (Figure 1) and against N at ratio 0.47
   (Figure 2).
3. Measured records (``--records`` runs this part alone): the DaISy SISO sets and CascadedTanks, the FMLS
   order sweep to max order 10 (m = 1). Per record: the worst ratio over orders of the sweep's white
   loss to the least-squares loss (C = 1, numpy lstsq on the same rows; must be <= 1), to the paper's
   one-pass FMLS loss, and to an independent prediction-error fit (``baselines_ls.pem_ararx``:
   data-level residuals and Jacobian, scipy ``least_squares`` joint in a, b, c, four starts); the selected
   order; the sweep's time against the LS sweep's in the same run. CascadedTanks also gets the validation
   fit (uVal/yVal, estimation means put back) and DC gain of both selected models.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
import tracemalloc

import numpy as np
import scipy.signal

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from pathlib import Path  # noqa: E402

from sysid.baselines_ls import cor_ls, ls_arx, msls, pem_ararx, regressor_matrix  # noqa: E402
from sysid.fmls import fmls  # noqa: E402
from sysid.order_sweep import order_sweep  # noqa: E402
from sysid.signals import prbs  # noqa: E402

SYSTEMS = {
    1: (np.array([1.0, -0.8]), np.array([1.0])),
    2: (np.array([1.0, -1.5, 0.7]), np.array([1.0, 0.5])),
    3: (np.convolve([1.0, -1.5, 0.7], [1.0, -0.5]), np.array([1.0, 0.5, 0.25])),
}
A2, B2, C2 = np.array([1.0, -1.5, 0.7]), np.array([1.0, 0.5]), np.array([1.0, 0.5])
THETA2 = np.array([-1.5, 0.7, 1.0, 0.5])


def record(A, B, C, N, ratio, seed, bits=7, warm=300):
    """m-sequence input; y = x + v, v = e / (C A) scaled to std(v)/std(x) = ratio."""
    rng = np.random.default_rng(seed)
    Np = 2**bits - 1
    seq = prbs(bits, periods=(N + warm) // Np + 2).u
    s = int(rng.integers(Np))
    u = seq[s : s + N + warm]
    x = scipy.signal.lfilter(np.r_[0.0, B], A, u)[warm:]
    v = scipy.signal.lfilter([1.0], np.convolve(C, A), rng.standard_normal(N + warm))[warm:]
    v *= ratio * x.std() / v.std()
    return np.ascontiguousarray(u[warm:]), x + v


def timeit_round_robin(fns: dict, budget_s: float, min_runs: int = 3, max_runs: int = 50) -> dict:
    """Median time of each call, the calls interleaved (one of each per round) so that they all see the
    same load on a shared machine; one warm-up round first."""
    for f in fns.values():
        f()
    times: dict = {k: [] for k in fns}
    t_end = time.perf_counter() + budget_s
    rounds = 0
    while rounds < min_runs or (time.perf_counter() < t_end and rounds < max_runs):
        for k, f in fns.items():
            t = time.perf_counter()
            f()
            times[k].append(time.perf_counter() - t)
        rounds += 1
    return {k: statistics.median(v) for k, v in times.items()}


def peak_floats(fn, N):
    tracemalloc.start()
    tracemalloc.reset_peak()
    fn()
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return peak / (8.0 * N)


def fmt_t(s):
    return f"{s * 1e3:9.3f} ms" if s < 1 else f"{s:9.3f} s "


def speed(quick):
    threads = os.environ.get("OPENBLAS_NUM_THREADS")
    print(f"## Speed: median time per call (OPENBLAS_NUM_THREADS={threads})\n")
    print(
        "| N | n=m | FMLS | FMLS (no resid.) | FMLS numpy engine | MSLS | MSLS (no resid.) | LS | COR-LS "
        "| FMLS/MSLS | FMLS/MSLS no resid. | peak FMLS / MSLS [N floats] |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    ratios = {}
    for N in (450, 10_000, 1_000_000):
        for n in (1, 2, 3):
            A, B = SYSTEMS[n]
            C = np.poly(-0.5 * np.ones(n))
            u, y = record(A, B, C, N + 0, 0.3, seed=n, bits=10)
            budget = (0.2 if quick else 0.6) if N < 1e6 else (0.5 if quick else 2.0)
            calls = {
                "fmls": lambda u=u, y=y, n=n: fmls(u, y, order=n, noise_order=n),
                "fmls0": lambda u=u, y=y, n=n: fmls(u, y, order=n, noise_order=n, residuals=False),
                "fmls_np": lambda u=u, y=y, n=n: fmls(u, y, order=n, noise_order=n, engine="numpy"),
                "msls": lambda u=u, y=y, n=n: msls(u, y, order=n, noise_order=n),
                "msls0": lambda u=u, y=y, n=n: msls(u, y, order=n, noise_order=n, residuals=False),
                "ls": lambda u=u, y=y, n=n: ls_arx(u, y, order=n),
                "cor": lambda u=u, y=y, n=n: cor_ls(u, y, order=n),
            }
            t = timeit_round_robin(calls, budget * len(calls))
            # same answer (sanity): FMLS == MSLS
            f, g = calls["fmls"](), calls["msls"]()
            diff = np.linalg.norm(np.r_[f.a, f.b] - np.r_[g.a, g.b]) / np.linalg.norm(np.r_[g.a, g.b])
            assert diff < 1e-6, diff
            pk_f = peak_floats(calls["fmls0"], N)
            pk_g = peak_floats(calls["msls0"], N)
            r, r0 = t["fmls"] / t["msls"], t["fmls0"] / t["msls0"]
            ratios[(N, n)] = (r, r0)
            print(
                f"| {N:>9,} | {n} | {fmt_t(t['fmls'])} | {fmt_t(t['fmls0'])} | {fmt_t(t['fmls_np'])} "
                f"| {fmt_t(t['msls'])} "
                f"| {fmt_t(t['msls0'])} | {fmt_t(t['ls'])} | {fmt_t(t['cor'])} | {r:.3f} | {r0:.3f} "
                f"| {pk_f:.2f} / {pk_g:.2f} |"
            )
    ok = all(r <= 0.2 for (N, _), (r, _r0) in ratios.items() if N >= 10_000)
    print(f"\nTarget FMLS <= 0.2 x MSLS at N = 1e4 and 1e6 (with residuals): {'met' if ok else 'NOT met'}")
    ok0 = all(r0 <= 0.2 for (N, _), (_r, r0) in ratios.items() if N >= 10_000)
    print(f"Target FMLS <= 0.2 x MSLS at N = 1e4 and 1e6 (estimation only): {'met' if ok0 else 'NOT met'}\n")


def rel(model):
    th = np.r_[model.a[1:], model.b]
    return float(np.linalg.norm(th - THETA2) / np.linalg.norm(THETA2))


METHODS = {
    "LS": lambda u, y: ls_arx(u, y, order=2),
    "COR-LS": lambda u, y: cor_ls(u, y, order=2),
    "MSLS": lambda u, y: msls(u, y, order=2, noise_order=1),
    "FMLS": lambda u, y: fmls(u, y, order=2, noise_order=1),
    "FMLS eq12 forced": lambda u, y: fmls(u, y, order=2, noise_order=1, ruu="closed_form"),
    "FMLS + 1 prewhitened LS step": lambda u, y: fmls(u, y, order=2, noise_order=1, refine=1),
    "FMLS white-loss minimiser": lambda u, y: fmls(u, y, order=2, noise_order=1, refine="pem"),
}

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
DAISY_SISO = {"flutter": (0, 1), "robot_arm": (0, 1), "dryer": (0, 1), "ballbeam": (0, 1),
              "exchanger": (1, 2), "heating_system": (1, 2)}


def _validation_fit(mod, ue, ye, uv, yv):
    y_sim = scipy.signal.lfilter(np.r_[np.zeros(mod.delay), mod.b], mod.a, uv - ue.mean()) + ye.mean()
    return 100 * (1 - np.linalg.norm(yv - y_sim) / np.linalg.norm(yv - yv.mean()))


def records(max_order=10):
    print(f"## Measured records: FMLS order sweep, max order {max_order}, noise_order 1\n")
    print("| record | N | worst loss / LS | best loss / LS | worst loss / one-pass | worst loss / PEM "
          "reference | orders without one-pass | selected (LS) | time fmls / LS sweep |")
    print("|---|---|---|---|---|---|---|---|---|")
    recs = {}
    for name, (i, o) in DAISY_SISO.items():
        X = np.loadtxt(DATA / "daisy" / f"{name}.dat")
        recs[name] = (X[:, i], X[:, o], 1.0)
    T = np.genfromtxt(DATA / "benchmarks" / "dataBenchmark.csv", delimiter=",", skip_header=1)
    recs["CascadedTanks"] = (T[:, 0], T[:, 2], 4.0)
    for name, (u, y, dt) in recs.items():
        order_sweep(u, y, dt=dt, max_order=2, estimator="fmls")  # warm-up (numba kernel)
        t = time.perf_counter()
        r = order_sweep(u, y, dt=dt, max_order=max_order, estimator="fmls", noise_order=1)
        t_f = time.perf_counter() - t
        t = time.perf_counter()
        ls = order_sweep(u, y, dt=dt, max_order=max_order, method="exact")
        t_ls = time.perf_counter() - t
        ud, yd = u - u.mean(), y - y.mean()
        t0 = r.sample_range[0]
        to_ls, to_one, to_pem = [], [], []
        for n, loss, mod in zip(r.orders, r.loss, r.models, strict=True):
            Phi = regressor_matrix(ud, yd, int(n), int(n), 1, t0)
            res = yd[t0:] - Phi @ np.linalg.lstsq(Phi, yd[t0:], rcond=None)[0]
            to_ls.append(loss / np.mean(res**2))
            if mod.one_pass is not None:
                to_one.append(loss / mod.one_pass.loss)
            to_pem.append(loss / pem_ararx(ud, yd, order=int(n), noise_order=1, first_row=t0).loss)
        singular = [int(m.order) for m in r.models if m.one_pass is None]
        print(f"| {name} | {y.size} | {max(to_ls):.6f} | {min(to_ls):.4f} | {max(to_one):.4f} "
              f"| {max(to_pem):.6f} | {singular or '-'} | {r.selected_order} ({ls.selected_order}) "
              f"| {t_f:.2f} s / {t_ls:.3f} s |")
    ue, ye, uv, yv = T[:, 0], T[:, 2], T[:, 1], T[:, 3]
    r = order_sweep(ue, ye, dt=4.0, max_order=max_order, estimator="fmls", noise_order=1)
    ls = order_sweep(ue, ye, dt=4.0, max_order=max_order, method="exact")
    for label, res in (("fmls", r), ("ls", ls)):
        m = res.models[res.selected_order - 1]
        extra = ""
        if label == "fmls":
            extra = (f" (the paper's one-pass estimate: DC gain {m.one_pass.dc_gain:.3f}, validation fit "
                     f"{_validation_fit(m.one_pass, ue, ye, uv, yv):.1f} %)")
        print(f"\nCascadedTanks {label}: order {res.selected_order}, validation fit "
              f"{_validation_fit(m, ue, ye, uv, yv):.1f} %, DC gain {m.dc_gain:.3f}{extra}")
    print()


def accuracy_table(title, xs, make, runs):
    print(title)
    print("| " + " | ".join(["x"] + list(METHODS)) + " |")
    print("|" + "---|" * (len(METHODS) + 1))
    for x in xs:
        errs = {k: [] for k in METHODS}
        for s in range(runs):
            u, y = make(x, s)
            for k, f in METHODS.items():
                errs[k].append(rel(f(u, y)))
        print("| " + " | ".join([f"{x:g}"] + [f"{100 * np.median(v):6.2f} %" for v in errs.values()]) + " |")
    print()


def accuracy(quick):
    runs = 30 if quick else 100
    print(f"## Accuracy on the paper's example (median relative error over {runs} seeded runs, m = 1)\n")
    accuracy_table(
        "Figure 1 trend: error vs noise/signal ratio std(v)/std(x), N = 450",
        [0.05, 0.1, 0.2, 0.3, 0.47, 0.6, 0.8, 1.0],
        lambda r, s: record(A2, B2, C2, 450, r, 10_000 + s),
        runs,
    )
    accuracy_table(
        "Figure 2 trend: error vs N, ratio 0.47",
        [150, 300, 450, 1000, 2000, 4500, 10_000, 30_000],
        lambda N, s: record(A2, B2, C2, int(N), 0.47, 20_000 + s),
        runs,
    )


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--records", action="store_true", help="only the measured-record table")
    args = ap.parse_args()
    t0 = time.perf_counter()
    if not args.records:
        speed(args.quick)
        accuracy(args.quick)
    records()
    print(f"(bench wall time {time.perf_counter() - t0:.1f} s)")


if __name__ == "__main__":
    main()
