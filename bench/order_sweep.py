"""Order-sweep speed: exact (the default) vs levinson vs the naive sweep (regressor + lstsq per order).

Run (one BLAS thread, as the workers do)::

    OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/order_sweep.py            # N = 1e4 and 1e6
    OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/order_sweep.py --sizes 10000 --repeat 5

Prints, per N (max_order = 20): the time of the sweep itself (parameters and loss of every order) for
each method, the whole ``sysid.order_sweep`` call (criteria, selection and the selected model's residuals,
tests, simulation and frequency responses), and the ratios against the naive sweep measured in the same
run. The naive sweep at N = 1e6 takes ~15 s: it runs once.

``--job`` instead times the in-process ``order_sweep`` job of ``bench/service.py`` (its 10^4-sample ARX
record, max order 20) exactly as the worker runs it, part by part, in CPU ms (median of ``--repeat``)::

    OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/order_sweep.py --job [--repeat 60]

the library call, the kind's ``compute`` (the sweep and the diagnostics the document shows), the result
document, its ``json.dumps``, the curves and their ``.npz`` bytes; target: the whole job <= 8 ms. Then the
exact route's triangular factor of ``[Phi y]`` on its own, both ways in the same run (interleaved): the
CholeskyQR2 the sweep uses and the Householder QR it falls back to on ill-conditioned records.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import scipy.signal

from sysid.arx import rms_scale
from sysid.order_sweep import _fit_all_orders, _regressor_r, order_sweep


def naive_sweep(u: np.ndarray, y: np.ndarray, max_order: int, delay: int = 1) -> list[np.ndarray]:
    """The baseline: build the interleaved regressor and call lstsq for every order (exact LS)."""
    N = y.size
    out = []
    for n in range(1, max_order + 1):
        t0 = n + max(delay - 1, 0)
        cols = []
        for k in range(1, n + 1):
            cols.append(y[t0 - k : N - k])
            cols.append(u[t0 - delay - k + 1 : N - delay - k + 1])
        Phi = np.column_stack(cols)
        theta, *_ = np.linalg.lstsq(Phi, y[t0:], rcond=None)
        out.append(theta)
    return out


def flutter_record(N: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Lightly damped 2-mode system (0.05 / 0.12 cycles/sample, zeta 0.02 / 0.05), white input, SNR 10."""
    rng = np.random.default_rng(seed)
    poles = []
    for f, z in ((0.05, 0.02), (0.12, 0.05)):
        wn = 2 * np.pi * f
        p = np.exp(-z * wn + 1j * wn * np.sqrt(1 - z * z))
        poles += [p, np.conj(p)]
    a = np.real(np.poly(poles))
    b = np.array([0.0, 0.5, -0.3, 0.2, 0.1])
    u = rng.standard_normal(N)
    yc = scipy.signal.lfilter(b, a, u)
    yn = scipy.signal.lfilter([1.0], a, rng.standard_normal(N))
    return u, yc + yn * np.sqrt(np.var(yc) / np.var(yn) / 10.0)


def best_of(repeat: int, fn, *args, **kwargs) -> float:
    best = np.inf
    for _ in range(repeat):
        t = time.perf_counter()
        fn(*args, **kwargs)
        best = min(best, time.perf_counter() - t)
    return best


def job_parts(repeat: int) -> None:
    """CPU ms of each part of the in-process job of ``bench/service.py`` (same record, params, code path)."""
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # the package, not bench/service.py
    from service.kinds import JobContext, get_kind

    spec = importlib.util.spec_from_file_location("bench_service", Path(__file__).with_name("service.py"))
    bench_service = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = bench_service  # its dataclasses look their module up there
    spec.loader.exec_module(bench_service)
    u, y = bench_service.arx(10_000)
    params_dict = bench_service.PARAMS
    kind = get_kind("order_sweep")
    params = kind.params_model(**params_dict)
    names = ["sysid.order_sweep (library call)", "job: compute (sweep + diagnostics)", "job: result document",
             "job: json.dumps of the document", "job: curves", "job: curves' .npz bytes"]

    def parts() -> list[float]:
        ctx = JobContext("job_b", "rec_b", 0.01, 0.0, {"u": u, "y": y}, ["u"], ["y"], [], params)
        t = [time.process_time()]
        order_sweep(u, y, dt=0.01, **params_dict)
        t.append(time.process_time())
        result = kind.compute(ctx)
        t.append(time.process_time())
        doc = kind.document(result)
        t.append(time.process_time())
        json.dumps(doc, default=float)
        t.append(time.process_time())
        curves = kind.curves(result, ctx)
        t.append(time.process_time())
        for c in curves:
            c.to_npz_bytes()
        t.append(time.process_time())
        return list(np.diff(t) * 1e3)

    parts()  # warm up
    runs = np.array([parts() for _ in range(repeat)])
    n_max = params_dict["max_order"]
    print(f"in-process order_sweep job, 10^4 samples, max_order {n_max}: CPU ms, median of {repeat}")
    for name, col in zip(names, runs.T, strict=True):
        print(f"  {name:38s} {np.median(col):7.2f}")
    print(f"  {'job: diagnostics (compute - library)':38s} {np.median(runs[:, 1] - runs[:, 0]):7.2f}")
    whole = np.median(runs[:, 1:].sum(axis=1))
    print(f"  {'whole job (compute .. npz bytes)':38s} {whole:7.2f}   target <= 8 ms: {whole <= 8.0}")

    # the factor of [Phi y] as the sweep forms it (detrended, RMS units, common range t0 = max_order)
    us, ys = u - u.mean(), y - y.mean()
    us, ys = us / rms_scale(us), ys / rms_scale(ys)
    solvers = {}

    def factor(cholesky: bool) -> float:
        t = time.process_time()
        solvers[cholesky] = _regressor_r(ys, us[None, :], n_max, (1,), n_max, cholesky=cholesky)[1]
        return (time.process_time() - t) * 1e3

    factor(True), factor(False)  # warm up
    times = np.array([[factor(True), factor(False)] for _ in range(repeat)])
    (q_min, h_min), (q_med, h_med) = times.min(axis=0), np.median(times, axis=0)
    shape = f"{us.size - n_max} x {2 * n_max + 1}"
    print(f"  factor of [Phi y] ({shape}), regressor copy included, CPU ms min / median of {repeat}:")
    print(f"    {solvers[True]:12s} (the sweep's)       {q_min:7.2f} / {q_med:.2f}")
    print(f"    {solvers[False]:12s} (Householder)      {h_min:7.2f} / {h_med:.2f}   "
          f"ratio {q_min / h_min:.2f} / {q_med / h_med:.2f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[10_000, 1_000_000])
    ap.add_argument("--max-order", type=int, default=20)
    ap.add_argument("--repeat", type=int, default=3, help="best of REPEAT for the fast methods")
    ap.add_argument("--job", action="store_true", help="the in-process service job, part by part")
    args = ap.parse_args()
    if args.job:
        job_parts(max(args.repeat, 30))
        return
    print(f"OPENBLAS_NUM_THREADS={os.environ.get('OPENBLAS_NUM_THREADS', '(unset)')}, "
          f"max_order={args.max_order}, numpy {np.__version__}, scipy {scipy.__version__}")
    for N in args.sizes:
        u, y = flutter_record(N)
        u = u - u.mean()
        y = y - y.mean()
        nmax = args.max_order
        # warm up (imports, FFT plans, BLAS)
        _fit_all_orders(y[:5000], u[:5000], nmax, 1, "levinson")
        _fit_all_orders(y[:5000], u[:5000], nmax, 1, "exact")

        t = time.perf_counter()
        th_naive = naive_sweep(u, y, nmax)
        t_naive = time.perf_counter() - t
        rep = args.repeat
        t_lev = best_of(rep, _fit_all_orders, y, u, nmax, 1, "levinson")
        t_ex = best_of(rep, _fit_all_orders, y, u, nmax, 1, "exact")
        t_full_lev = best_of(rep, order_sweep, u, y, max_order=nmax, method="levinson")
        t_full_ex = best_of(rep, order_sweep, u, y, max_order=nmax)  # the default method, exact
        # what the caller did not ask for is lazy: the Welch estimate runs on first use of frequency_data
        t_welch = best_of(rep, lambda u=u, y=y, n=nmax: order_sweep(u, y, max_order=n).model.frequency_data)
        t_welch -= t_full_ex

        ex = _fit_all_orders(y, u, nmax, 1, "exact")
        lev = _fit_all_orders(y, u, nmax, 1, "levinson")
        # the naive sweep uses each order's own rows; exact uses the common range: same within end effects
        d_ex = max(np.linalg.norm(a - b) / np.linalg.norm(b) for a, b in zip(ex.theta, th_naive, strict=True))
        d_lev = np.linalg.norm(lev.theta[3] - ex.theta[3]) / np.linalg.norm(ex.theta[3])

        print(f"\nN = {N:,}  (exact solver: {ex.solver})")
        print(f"  naive (regressor + lstsq per order)   {t_naive * 1e3:10.1f} ms   1.0x")
        print(f"  levinson sweep                         {t_lev * 1e3:10.1f} ms   {t_naive / t_lev:8.1f}x")
        print(f"  exact sweep                            {t_ex * 1e3:10.1f} ms   {t_naive / t_ex:8.1f}x")
        print(f"  order_sweep(method='levinson') whole   {t_full_lev * 1e3:10.1f} ms   "
              f"{t_naive / t_full_lev:8.1f}x")
        print(f"  order_sweep() whole (default: exact)   {t_full_ex * 1e3:10.1f} ms   "
              f"{t_naive / t_full_ex:8.1f}x")
        print(f"  + frequency_data on first use (Welch)  {max(t_welch, 0.0) * 1e3:10.1f} ms")
        print(f"  max rel. difference exact vs naive (all orders): {d_ex:.2e}; "
              f"levinson vs exact at the true order 4: {d_lev:.2e}")
        if N >= 1_000_000:
            ok = [t_naive / t_full_ex >= 100, t_full_ex < 0.3, t_full_ex <= 0.1]
            print(f"  targets: default whole call >= 100x naive: {ok[0]}, < 0.3 s: {ok[1]}, "
                  f"<= 0.1 s: {ok[2]}")


if __name__ == "__main__":
    main()
