"""Validation fit of the selected ARX model against an independent computation, and dead-time estimation.

Run::

    OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/validation_fit.py

Per record (DaISy dryer, heating_system, robot_arm with a 70/30 split; CascadedTanks with its validation
record): the order the sweep selects (max_order 10, BIC, exact), the validation fit ``sysid.validate``
reports, and the same number from numpy's lstsq on the sweep's rows simulated with
``scipy.signal.lfilter`` with the estimation means put back. Then ``delay="auto"`` on 20 seeds of a
second-order system with a 5-sample dead time.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import scipy.signal

import sysid

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
MAX_ORDER = 10


def independent_fit(u_est, y_est, u_val, y_val, n: int, delay: int) -> float:
    mu, my = u_est.mean(), y_est.mean()
    u, y = u_est - mu, y_est - my
    N, t0 = y.size, MAX_ORDER + max(delay - 1, 0)
    Phi = np.column_stack([-y[t0 - i : N - i] for i in range(1, n + 1)]
                          + [u[t0 - delay - j : N - delay - j] for j in range(n)])
    th = np.linalg.lstsq(Phi, y[t0:], rcond=None)[0]
    y_sim = scipy.signal.lfilter(np.r_[np.zeros(delay), th[n:]], np.r_[1.0, th[:n]], u_val - mu) + my
    return 100.0 * (1.0 - np.linalg.norm(y_val - y_sim) / np.linalg.norm(y_val - y_val.mean()))


def records():
    for name, iu, iy in (("dryer", 0, 1), ("heating_system", 1, 2), ("robot_arm", 0, 1)):
        X = np.loadtxt(DATA / "daisy" / f"{name}.dat")
        s = int(round(X.shape[0] * 0.7))
        yield name, X[:s, iu], X[:s, iy], X[s:, iu], X[s:, iy]
    T = np.genfromtxt(DATA / "benchmarks" / "dataBenchmark.csv", delimiter=",", skip_header=1)
    yield "CascadedTanks", T[:, 0], T[:, 2], T[:, 1], T[:, 3]


def main() -> None:
    print(f"{'record':<16}{'order':>6}{'delay':>6}{'sysid fit %':>14}{'independent %':>15}{'diff':>10}")
    for name, ue, ye, uv, yv in records():
        for delay in (1, "auto"):
            r = sysid.order_sweep(ue, ye, max_order=MAX_ORDER, delay=delay)
            v = sysid.validate(r.model, uv, yv)
            ref = independent_fit(ue, ye, uv, yv, r.selected_order, r.delay)
            fit = v.fit_percent
            diff = abs(fit - ref) if np.isfinite(fit) else float("nan")
            print(f"{name:<16}{r.selected_order:>6}{r.delay:>6}{fit:>14.3f}{ref:>15.3f}{diff:>10.1e}")
    hits = 0
    for seed in range(20):
        rng = np.random.default_rng(100 + seed)
        u = rng.standard_normal(2000)
        a = [1.0, -1.5, 0.7]
        y = scipy.signal.lfilter(np.r_[np.zeros(5), 1.0, 0.5], a, u)
        y += scipy.signal.lfilter([1.0], a, 0.2 * rng.standard_normal(2000))
        r = sysid.order_sweep(u, y, delay="auto")
        hits += r.delay == 5 and r.selected_order == 2
    print(f"\ndelay='auto', 5-sample dead time, order 2, N = 2000: delay 5 and order 2 in {hits} of 20 seeds")


if __name__ == "__main__":
    main()
