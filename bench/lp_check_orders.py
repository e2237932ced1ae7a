"""Accuracy table of the LP check's order detection on simulated systems of known order.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/lp_check_orders.py               # the whole table
    OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/lp_check_orders.py --seeds 3 --systems S2z

Systems (issue 13): S3 = 2.5/((s+1)(s^2+s+2.5)), true (n, r) = (3, 0), and
S2z = pi^2 (1 + s/2)/(s^2 + 0.6 pi s + pi^2), true (2, 1). N = 2000 samples, dt = 0.05 s, input white
noise through a 4th-order 1 Hz Butterworth filter (simulated on a 10x finer grid), white output noise of
0, 1 and 5 % of the output's standard deviation; ``b0`` is the true b_0. Each cell of the table counts the
seeds (out of ``--seeds``) whose detected order is the true one, for assumed orders p = 4..8, q = 1..4.
The same records are built by :func:`record`, which the test suite uses for its representative subset.
"""

from __future__ import annotations

import argparse
import time
from collections import Counter

import numpy as np
from scipy import signal

from sysid.lp_check import lp_check

DT = 0.05
N_SAMPLES = 2000
# (numerator, denominator) descending powers of s, and the true (n, r)
SYSTEMS = {
    "S3": ((np.array([2.5]), np.polymul([1.0, 1.0], [1.0, 1.0, 2.5])), (3, 0)),
    "S2z": ((np.pi**2 * np.array([0.5, 1.0]), np.array([1.0, 0.6 * np.pi, np.pi**2])), (2, 1)),
}
NOISES = (0.0, 0.01, 0.05)
PS = (4, 5, 6, 7, 8)
QS = (1, 2, 3, 4)


def record(
    system: str, seed: int, noise: float, n_samples: int = N_SAMPLES, dt: float = DT, fine: int = 10
) -> tuple[np.ndarray, np.ndarray]:
    """Band-limited random input and the system's output (plus ``noise`` x its std of white noise)."""
    (num, den), _ = SYSTEMS[system]
    rng = np.random.default_rng(seed)
    tf = np.arange(n_samples * fine) * dt / fine
    bb, aa = signal.butter(4, 1.0, fs=fine / dt)
    uf = signal.lfilter(bb, aa, rng.standard_normal(tf.size))
    uf /= uf.std()
    _, yf, _ = signal.lsim((num, den), uf, tf)
    u, y = uf[::fine], yf[::fine]
    return u, y + noise * y.std() * rng.standard_normal(n_samples)


def b0_of(system: str) -> float:
    """The true b_0 (the normalisation lp_check is given)."""
    (num, _), _ = SYSTEMS[system]
    return float(num[-1])


def detected(system: str, seed: int, noise: float, p: int, q: int) -> tuple[int, int]:
    u, y = record(system, seed, noise)
    res = lp_check(u, y, dt=DT, p=p, q=q, b0=b0_of(system))
    return res.detected_order["n"], res.detected_order["r"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--systems", nargs="*", default=list(SYSTEMS))
    ap.add_argument("--p", type=int, nargs="*", default=list(PS))
    ap.add_argument("--q", type=int, nargs="*", default=list(QS))
    ap.add_argument("--noise", type=float, nargs="*", default=list(NOISES))
    args = ap.parse_args()
    t0 = time.perf_counter()
    worst = args.seeds
    for system in args.systems:
        truth = SYSTEMS[system][1]
        print(f"\n{system}: true (n, r) = {truth}; cells: seeds (of {args.seeds}) detecting it")
        heads = "  ".join(f"noise {100 * nz:>4.1f} %" for nz in args.noise)
        print(f"{'p':>3} {'q':>3}  {heads}  misses")
        for p in args.p:
            for q in args.q:
                if q > p:
                    continue
                cells, misses = [], Counter()
                for noise in args.noise:
                    got = [detected(system, s, noise, p, q) for s in range(args.seeds)]
                    hits = sum(g == truth for g in got)
                    worst = min(worst, hits)
                    cells.append(f"{hits:>12d}")
                    misses.update(g for g in got if g != truth)
                miss_txt = ", ".join(f"{k}x{v}" for k, v in misses.most_common(3))
                print(f"{p:>3} {q:>3}  " + "  ".join(cells) + f"  {miss_txt}", flush=True)
    print(f"\nworst cell: {worst}/{args.seeds}; {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
