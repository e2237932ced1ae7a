"""Bench: recursive closed-loop subspace (API / PAST / FAPI) vs TV-ERA on the two-link arm (issue 6).

10 000 samples at M = 10, 15, 20, all in one run; the paper's Table 3: 8.84 / 10.74 / 14.14 s (recursive)
and 26.29 / 36.96 / 52.68 s (TV-ERA). Targets: API at M = 20 <= 0.15 s on one core and >= 10x faster
than TV-ERA in the same run; memory not growing with N beyond the per-sample results.

Times are CPU seconds of the whole call (one thread: the machine's other load inflates them far less than
the wall clock). Also printed: the per-sample cost of both B routes at M = 10 / 20 / 30 (issue 17: the
Markov route at M = 30 within 2x of M = 10) and the bytes per sample of the stored result (the kind's
state_space.npz and curves), with a WH2009-size job (188 000 samples) written through the kind.

Run: OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/subspace.py
     OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/subspace.py routes storage   (those parts only)
     OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/subspace.py lag   (the tracking-lag decomposition of
     docs/subspace.md: where the ~90-sample lag of the arm's w_d1 comes from; ~40 s)
"""

from __future__ import annotations

import os
import sys
import time
import tracemalloc
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the service package, not bench/service.py

import numpy as np  # noqa: E402

from sysid.subspace import _ARRAY_FIELDS, closed_loop_subspace  # noqa: E402
from sysid.subspace import examples as ex  # noqa: E402
from sysid.subspace.baselines import tv_era  # noqa: E402

N = 10_000
PAPER_REC = {10: 8.84, 15: 10.74, 20: 14.14}
PAPER_ERA = {10: 26.29, 15: 36.96, 20: 52.68}


def best_cpu(fn, repeats: int) -> tuple[float, float]:
    """(CPU s, wall s) of the fastest of ``repeats`` calls (by CPU time: one thread, so CPU time is what
    the call costs whatever else runs on the machine)."""
    best = (np.inf, np.inf)
    for _ in range(repeats):
        c0, w0 = time.process_time(), time.perf_counter()
        fn()
        c, w = time.process_time() - c0, time.perf_counter() - w0
        if c < best[0]:
            best = (c, w)
    return best


def main() -> None:
    rec = ex.two_link_arm(0, snr=50, n_samples=N)
    closed_loop_subspace(rec.r[:2000], rec.y[:2000], dt=rec.dt, order=4, hankel_rows=10)  # JIT warm-up
    for tr in ("past", "fapi", "trend"):
        closed_loop_subspace(rec.r[:2000], rec.y[:2000], dt=rec.dt, order=4, hankel_rows=10, tracker=tr)
    print(f"two-link arm, N = {N} samples, 4 outputs, 2 references, order 4, OPENBLAS_NUM_THREADS="
          f"{os.environ.get('OPENBLAS_NUM_THREADS')}")
    print("CPU s of the whole call, best of 5 (one thread: what the call costs whatever else runs)")
    print(f"{'M':>3} {'API s':>8} {'PAST s':>8} {'FAPI s':>8} {'TREND s':>8} {'TREND+h s':>9} "
          f"{'TV-ERA s':>9} {'ERA/API':>8} {'paper rec':>10} {'paper ERA':>10} {'paper/API':>10}")
    rows = []
    for M in (10, 15, 20):
        t = {}
        for tr in ("api", "past", "fapi", "trend"):
            t[tr] = best_cpu(lambda tr=tr, M=M: closed_loop_subspace(
                rec.r, rec.y, dt=rec.dt, order=4, hankel_rows=M, forgetting=0.98, tracker=tr), 5)[0]
        t["trend_h"] = best_cpu(lambda M=M: closed_loop_subspace(  # with a horizon (W0 + h W1 as well)
            rec.r, rec.y, dt=rec.dt, order=4, hankel_rows=M, forgetting=0.98, tracker="trend", horizon=M),
            5)[0]
        p = M + 20 - 1
        r_ens, y_ens = ex.two_link_arm_ensemble(2 * 2 * p, 1, snr=50, n_samples=N)
        t["era"] = best_cpu(lambda M=M, r_ens=r_ens, y_ens=y_ens: tv_era(
            r_ens, y_ens, dt=rec.dt, order=4, hankel_rows=M, hankel_cols=20), 1)[0]
        rows.append((M, t))
        print(f"{M:>3} {t['api']:>8.3f} {t['past']:>8.3f} {t['fapi']:>8.3f} {t['trend']:>8.3f} "
              f"{t['trend_h']:>9.3f} {t['era']:>9.2f} "
              f"{t['era'] / t['api']:>8.1f} {PAPER_REC[M]:>10.2f} {PAPER_ERA[M]:>10.2f} "
              f"{PAPER_REC[M] / t['api']:>10.0f}")
    api20 = rows[-1][1]["api"]
    era20 = rows[-1][1]["era"]
    mk20 = best_cpu(lambda: closed_loop_subspace(rec.r, rec.y[:, :2], dt=rec.dt, order=4, hankel_rows=20),
                    5)[0]
    print(f"the same with 2 outputs (Markov route for B), API, M=20: {mk20:.3f} s")
    print(f"targets: API at M=20 {api20:.3f} s (<= 0.15: {'met' if api20 <= 0.15 else 'NOT met'}); "
          f"TV-ERA/API {era20 / api20:.0f}x (>= 10: {'met' if era20 / api20 >= 10 else 'NOT met'})")
    print("TV-ERA: ensemble of 4 (M + 19) zero-initial-state experiments (least-squares Markov parameters "
          "need >= 2 (M + 19)), 20 Hankel columns, batched numpy SVDs")

    # memory: peak traced allocation vs N; the growth should be the per-sample results only
    per_sample = None
    peaks = {}
    for n in (10_000, 40_000):
        r2 = np.tile(rec.r, (n // N, 1))
        y2 = np.tile(rec.y, (n // N, 1))
        tracemalloc.start()
        res = closed_loop_subspace(r2, y2, dt=rec.dt, order=4, hankel_rows=20)
        peaks[n] = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        per_sample = sum(getattr(res, f).nbytes for f in _ARRAY_FIELDS) / n
        del res
    growth = (peaks[40_000] - peaks[10_000]) / 30_000
    print(f"memory: peak {peaks[10_000] / 1e6:.1f} MB at N=10k, {peaks[40_000] / 1e6:.1f} MB at N=40k; "
          f"growth {growth:.0f} B/sample vs {per_sample:.0f} B/sample of returned results "
          f"(ratio {growth / per_sample:.2f}: the rest is transient per-sample work arrays, eigenvalues)")


def routes() -> None:
    """Per-sample cost of the direct and Markov B routes on the same record (the arm: 4 outputs = order, so
    both routes apply), M = 10 / 20 / 30, as CPU time of the whole call (one thread, so the machine's other
    load inflates it less than the wall clock); the Markov route with its default schedule (an exact solve
    every ``markov_refresh(M)`` samples, docs/subspace.md) and with a solve every sample; ``markov_b`` alone
    (a numba loop over one call) on a 4-output and a 2-output basis."""
    from numba import njit

    import sysid.subspace as subspace
    from sysid.subspace._kernel import markov_refresh, run_loop
    from sysid.subspace.realisation import markov_b

    @njit(cache=False)
    def b_steps(W, G, m, r, M, B, k):  # noqa: ANN001, ANN202
        for _ in range(k):
            markov_b(W, G, m, r, M, B)

    def every_sample(*args):  # noqa: ANN002, ANN202
        return run_loop(*args, 1)

    def call(route: str, M: int, exact: bool = False) -> None:
        subspace.run_loop = every_sample if exact else run_loop
        try:
            closed_loop_subspace(rec.r, rec.y, dt=rec.dt, order=4, hankel_rows=M, b_route=route)
        finally:
            subspace.run_loop = run_loop

    rec = ex.two_link_arm(0, snr=50, n_samples=N)
    r2000, y2000 = rec.r[:2000], rec.y[:2000]
    for route in ("direct", "markov"):
        closed_loop_subspace(r2000, y2000, dt=rec.dt, order=4, hankel_rows=10, b_route=route)
    subspace.run_loop = every_sample
    closed_loop_subspace(r2000, y2000, dt=rec.dt, order=4, hankel_rows=10, b_route="markov")
    subspace.run_loop = run_loop
    rounds = 9
    print(f"B routes, per-sample cost of the whole call (us CPU, fastest of {rounds} rounds that time every "
          f"configuration in turn; wall of that call in brackets), arm, 4 outputs, 2 references, order 4; "
          f"markov_b alone (us a call) on a 4- and a 2-output basis:")
    print(f"{'M':>3} {'refresh':>7} {'direct us':>16} {'markov us':>16} {'markov/direct':>14} "
          f"{'markov, solve every sample':>27} {'markov_b m=4':>13} {'markov_b m=2':>13}")
    configs = [(M, key, route, exact) for M in (10, 20, 30)
               for key, route, exact in (("direct", "direct", False), ("markov", "markov", False),
                                         ("exact", "markov", True))]
    rng = np.random.default_rng(0)
    alone = {}  # markov_b alone: random basis and G, 4 and 2 outputs, 2 references, order 4
    for M in (10, 20, 30):
        for m in (4, 2):
            alone[M, m] = (rng.standard_normal((m * M, 4)), rng.standard_normal((m * M, 2 * M + 1)),
                           np.zeros((4, 2)))
            b_steps(*alone[M, m][:2], m, 2, M, alone[M, m][2], 10)
    cpu = {(M, key): np.inf for M, key, _, _ in configs} | {(M, f"alone{m}"): np.inf for M, m in alone}
    wall = dict(cpu)
    k_alone = 1000
    for _ in range(rounds):  # interleaved: a burst of other load hits one round, not one configuration
        for M, key, route, exact in configs:
            c, w = best_cpu(lambda route=route, M=M, exact=exact: call(route, M, exact), 1)
            if c < cpu[M, key]:
                cpu[M, key], wall[M, key] = c, w
        for (M, m), (W, G, B) in alone.items():
            c = best_cpu(lambda W=W, G=G, B=B, M=M, m=m: b_steps(W, G, m, 2, M, B, k_alone), 1)[0]
            cpu[M, f"alone{m}"] = min(cpu[M, f"alone{m}"], c)
    cost = {}
    for M in (10, 20, 30):
        t = {key: cpu[M, key] / N * 1e6 for key in ("direct", "markov", "exact")}
        w = {key: wall[M, key] / N * 1e6 for key in ("direct", "markov", "exact")}
        for m in (4, 2):
            t[f"alone{m}"] = cpu[M, f"alone{m}"] / k_alone * 1e6
        cost[M] = t
        print(f"{M:>3} {markov_refresh(M):>7} {t['direct']:>7.2f} ({w['direct']:>6.2f}) "
              f"{t['markov']:>7.2f} ({w['markov']:>6.2f}) {t['markov'] / t['direct']:>14.2f} "
              f"{t['exact']:>17.2f} ({w['exact']:>6.2f}) {t['alone4']:>13.2f} {t['alone2']:>13.2f}")
    ratio = cost[30]["markov"] / cost[10]["markov"]
    print(f"Markov route M=30 / M=10: {ratio:.2f}x whole call ({'met' if ratio <= 2 else 'NOT met'} <= 2x; "
          f"solving every sample {cost[30]['exact'] / cost[10]['exact']:.2f}x, markov_b alone "
          f"{cost[30]['alone4'] / cost[10]['alone4']:.2f}x); direct route "
          f"{cost[30]['direct'] / cost[10]['direct']:.2f}x")
    api20 = cpu[20, "direct"]
    print(f"10^4 samples at M=20 (API, direct route, the main table's call): {api20:.3f} s CPU "
          f"({'met' if api20 <= 0.15 else 'NOT met'} <= 0.15 s)")


def storage() -> None:
    """Bytes per sample of what a job stores (state_space.npz + curves), n = 4, 2 outputs, 2 references,
    10 000 samples; and a WH2009-size job (188 000 samples, SISO, n = 4) written through the kind."""
    from service.kinds.base import JobContext
    from service.kinds.closed_loop_subspace import KIND, ClosedLoopSubspaceParams

    def job_bytes(r, y, dt, **params):  # noqa: ANN001, ANN202
        ch = {f"r{i}": r[:, i] for i in range(r.shape[1])} | {f"y{i}": y[:, i] for i in range(y.shape[1])}
        ctx = JobContext(job_id="b", record_id="b", dt=dt, t0=0.0, channels=ch, inputs=[],
                         outputs=[f"y{i}" for i in range(y.shape[1])],
                         references=[f"r{i}" for i in range(r.shape[1])],
                         params=ClosedLoopSubspaceParams(**params))
        t0 = time.perf_counter()
        res = KIND.compute(ctx)
        art = sum(len(b) for b in KIND.artifacts(res, ctx).values())
        cur = sum(len(c.to_npz_bytes()) for c in KIND.curves(res, ctx))
        return art, cur, time.perf_counter() - t0

    rec = ex.two_link_arm(0, snr=50, n_samples=N)
    print("stored result, bytes per sample (state_space.npz compressed; curves as the service stores them):")
    for label, extra in (("default (float32)", {}),
                         ("store_precision float64", {"store_precision": "float64"}),
                         ("store_every 10", {"store_every": 10})):
        art, cur, _ = job_bytes(rec.r, rec.y[:, :2], rec.dt, order=4, hankel_rows=20, **extra)
        print(f"   n=4, 2 outputs, 2 references, {label:<24}: npz {art / N:6.1f} B/sample, curves "
              f"{cur / N:6.1f} B/sample, total {(art + cur) / N:6.1f}")
    n_wh = 188_000
    path = Path(__file__).resolve().parents[2] / "shared" / "data" / "benchmarks"
    path = path / "WienerHammerBenchmark.csv"
    if path.exists():
        a = np.genfromtxt(path, delimiter=",", skip_header=1, usecols=(0, 1))
        r_wh, y_wh, dt_wh, what = a[:, :1], a[:, 1:], 1 / 51200, "WH2009"
    else:
        r_wh = np.random.default_rng(0).standard_normal((n_wh, 1))
        y_wh = np.convolve(r_wh[:, 0], 0.9 ** np.arange(50))[:n_wh, None]
        dt_wh, what = 1e-3, "a simulated record of WH2009's size"
    art, cur, el = job_bytes(r_wh, y_wh, dt_wh, order=4, hankel_rows=20)
    print(f"   {what} ({len(r_wh)} samples, SISO, n=4, M=20, defaults): npz {art / 1e6:.1f} MB + curves "
          f"{cur / 1e6:.1f} MB = {(art + cur) / 1e6:.1f} MB ({'met' if art + cur <= 40e6 else 'NOT met'} "
          f"<= 40 MB), compute + outputs {el:.1f} s")


def _ramp_lag(rec, fd: np.ndarray, a: int = 2000, b: int = 3500) -> np.ndarray:
    tf, _ = rec.true_modes()
    return np.array([np.mean((tf[a:b, j] - fd[a:b, j]) / np.gradient(tf[:, j])[a:b]) for j in (0, 1)])


def _modes_of(A: np.ndarray, dt: float, start: int) -> np.ndarray:
    from sysid.subspace.realisation import track_modes

    poles = np.full((A.shape[0], 4), np.nan + 0j)
    poles[start:] = np.linalg.eigvals(A[start:])
    return track_modes(poles, dt, 2, start)[0]


def lag() -> None:
    """Decompose the tracking lag on a ramp (noise-free): pipeline, perfect projection, shift invariance."""
    rec, Acl = ex.two_link_arm_ramp()  # force ramped 20 -> 10 N over 10-40 s: a constant drift rate
    N = rec.r.shape[0]
    print("ramp lag in samples (mode 1, mode 2); arm, force ramp 20 -> 10 N over 10-40 s, noise-free")
    print("1) the full pipeline (closed_loop_subspace), tracker forgetting beta, projection forgetting lam:")
    for beta, lam, M in ((0.98, 0.98, 20), (0.98, 0.9, 20), (0.98, 0.995, 20), (0.95, 0.98, 20),
                         (0.9, 0.98, 20), (0.98, 0.98, 10), (0.98, 0.98, 40)):
        res = closed_loop_subspace(rec.r, rec.y, dt=rec.dt, order=4, hankel_rows=M, forgetting=beta,
                                   projection_forgetting=lam)
        print(f"   beta={beta} lam={lam} M={M}: {np.round(_ramp_lag(rec, res.frequency_hz), 1)}  "
              f"(beta/(1-beta) = {beta / (1 - beta):.0f}, (M-1)/2 = {(M - 1) / 2:.1f}, "
              f"p/2 = {(2 * M + 1) / 2:.1f})")
    x = rec.y_clean
    print("2) perfect projection: z(k) = the exact free response Gamma(k-M+1) x(k-M+1), exact principal "
          "subspace of sum beta^j z z^T:")
    for M in (5, 20):
        for beta in (0.8, 0.98):
            R = np.zeros((4 * M, 4 * M))
            A = np.zeros((N, 4, 4))
            for t in range(M - 1, N):
                t0 = t - M + 1
                xs = x[t0].copy()
                zz = []
                for i in range(M):
                    zz.append(xs.copy())
                    xs = Acl[t0 + i] @ xs
                z = np.concatenate(zz)
                R *= beta
                R += np.outer(z, z)
                if t > 1000:
                    V = np.linalg.eigh(R)[1][:, -4:]
                    A[t] = np.linalg.lstsq(V[:-4], V[4:], rcond=None)[0]
            print(f"   M={M} beta={beta}: {np.round(_ramp_lag(rec, _modes_of(A, rec.dt, 1100)), 1)}")
    print("3) shift invariance alone: A from the exact Gamma(k-M+1) of the window (no data, no averaging):")
    for M in (5, 10, 20):
        A = np.zeros((N, 4, 4))
        for t in range(1000, N):
            t0 = t - M + 1
            Ph = np.eye(4)
            blocks = []
            for i in range(M):
                blocks.append(Ph.copy())
                Ph = Acl[t0 + i] @ Ph
            Gm = np.vstack(blocks)
            A[t] = np.linalg.lstsq(Gm[:-4], Gm[4:], rcond=None)[0]
        lags = np.round(_ramp_lag(rec, _modes_of(A, rec.dt, 1100)), 2)
        print(f"   M={M}: {lags}  ((M-1)/2 = {(M - 1) / 2})")
    print("4) bound for any lag compensation: MAPE % (w_d1, w_d2, zeta1, zeta2) of the estimate against "
          "the truth L samples earlier, two-link arm seed 0:")
    for snr in (None, 30):
        r2 = ex.two_link_arm(0, snr=snr)
        res = closed_loop_subspace(r2.r, r2.y, dt=r2.dt, order=4, hankel_rows=20, forgetting=0.98)
        fd, z = r2.true_modes()
        s, n2 = len(fd) // 20, len(fd)
        for L in (0, 60, 90):
            e = [100 * np.mean(np.abs(a[s + L:, j] - b[s:n2 - L, j]) / b[s:n2 - L, j])
                 for a, b in ((res.frequency_hz, fd), (res.damping_ratio, z)) for j in (0, 1)]
            print(f"   SNR {snr}, L={L}: {np.round(e, 3)}")


if __name__ == "__main__":
    parts = {"main": main, "routes": routes, "storage": storage, "lag": lag}
    for part in sys.argv[1:] or ["main", "routes", "storage"]:
        parts[part]()
