"""Bench: the closed-loop subspace kind on real records against batch peers (SIPPY N4SID/MOESP/CVA, nfoursid).

Every model is judged the same way on the same split: estimated on the estimation samples, then simulated
on the validation samples from an initial state and output offsets fitted by least squares over the
first ``max(2 M, 4 n)`` validation samples (what ``closed_loop_subspace`` does); fit
``100 (1 - |y - y_sim| / |y - mean(y)|)`` per output; modes from the eigenvalues of ``A``.

Run ours (the project's venv):      OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/subspace_peers.py
Run the peers (a venv with numpy, scipy, pandas, sippy-unipi, nfoursid, mcap; not runtime dependencies):
                                    OPENBLAS_NUM_THREADS=1 <venv>/bin/python bench/subspace_peers.py --peers
Both print one table per data set; `--json PATH` also writes the figures. `--auto`: forgetting="auto" on the
paper's simulations. `--mode1` (ours): how well
robot_arm's data pin down the damping of its first mode (by segment, and the fit against a set damping).
Data: ../shared/data (or $SYSID_DATA).
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

DATA = Path(os.environ.get("SYSID_DATA", Path(__file__).resolve().parents[1] / ".." / "shared" / "data"))
BLOCK_ROWS = 20


def _csv(path: Path) -> np.ndarray:
    a = np.genfromtxt(path, delimiter=",", skip_header=1)
    return a[:, ~np.all(np.isnan(a), axis=0)]


def cartpole_state(path: Path) -> dict[str, np.ndarray]:
    """The ``/cartpole/state`` messages of a cart-pole MCAP (JSON encoding) as arrays by field."""
    from mcap.reader import make_reader

    rows = []
    with open(path, "rb") as fh:
        for _, _channel, message in make_reader(fh).iter_messages(topics=["/cartpole/state"]):
            rows.append(json.loads(message.data))
    return {k: np.array([row[k] for row in rows], dtype=float) for k in rows[0]}


def datasets() -> dict[str, dict]:
    """name -> r (N, refs), y (N, outs), dt, est (slice), val (slice), order."""
    out = {}
    ra = np.loadtxt(DATA / "daisy" / "robot_arm.dat")
    out["robot_arm"] = {"r": ra[:, :1], "y": ra[:, 1:], "dt": 1.0, "est": slice(0, 600),
                        "val": slice(600, None), "order": 6}
    sb = _csv(DATA / "benchmarks" / "SNLS80mV.csv")
    out["silverbox"] = {"r": sb[:, :1], "y": sb[:, 1:2], "dt": 2**14 / 1e7, "est": slice(40_000, 50_000),
                        "val": slice(50_000, 60_000), "order": 4}
    cd = np.loadtxt(DATA / "daisy" / "CD_player_arm.dat")
    out["cd_player_arm"] = {"r": cd[:, :2], "y": cd[:, 2:], "dt": 1.0, "est": slice(0, 1024),
                            "val": slice(1024, None), "order": 4}
    cp = cartpole_state(DATA / "mcap" / "cartpole_simulation_example.mcap")
    out["cartpole"] = {"r": cp["cart_acceleration"][:, None],
                       "y": np.column_stack([cp["cart_position"], cp["pole_angle"]]), "dt": 0.1,
                       "est": slice(0, 260), "val": slice(260, None), "order": 4}
    return out


def modes(A: np.ndarray, dt: float) -> list[tuple[float, float]]:
    """(damped frequency Hz, damping ratio) of the complex pole pairs of ``A``, by frequency."""
    lam = np.linalg.eigvals(A)
    s = np.log(lam[lam.imag > 1e-9 * np.maximum(1, np.abs(lam))].astype(complex)) / dt
    return sorted((float(abs(v.imag) / (2 * np.pi)), float(-v.real / abs(v))) for v in s)


def validation_fit(A, B, C, D, r: np.ndarray, y: np.ndarray, rows: int) -> np.ndarray:
    """Fit % per output of ``x+ = A x + B r``, ``y = C x + D r`` on (r, y), initial state and offsets by
    least squares over the first ``max(2 rows, 4 n)`` samples, then the mean error removed."""
    n, m = A.shape[0], C.shape[0]
    N = len(r)
    L = min(N, max(2 * rows, 4 * n))

    def sim(x0, with_input):
        x = x0.copy()
        out = np.empty((N, m))
        for t in range(N):
            out[t] = C @ x + (D @ r[t] if with_input else 0)
            x = A @ x + (B @ r[t] if with_input else 0)
        return out

    forced = sim(np.zeros(n), True)
    free = np.column_stack([sim(np.eye(n)[i], False)[:L].ravel() for i in range(n)])
    Phi = np.hstack([free, np.kron(np.ones((L, 1)), np.eye(m))])
    sol = np.linalg.lstsq(Phi, (y[:L] - forced[:L]).ravel(), rcond=None)[0]
    ysim = forced + sim(sol[:n], False)
    ysim += (y - ysim).mean(axis=0)
    return 100 * (1 - np.linalg.norm(y - ysim, axis=0) / np.linalg.norm(y - y.mean(axis=0), axis=0))


def peers(d: dict) -> dict[str, dict]:
    from sippy_unipi import system_identification

    r_est, y_est = d["r"][d["est"]], d["y"][d["est"]]
    r_val, y_val = d["r"][d["val"]], d["y"][d["val"]]
    res = {}
    for method in ("N4SID", "MOESP", "CVA"):
        t0 = time.perf_counter()
        sys_ = system_identification(y_est.T.copy(), r_est.T.copy(), method, SS_fixed_order=d["order"],
                                     SS_f=BLOCK_ROWS, SS_p=BLOCK_ROWS, centering="MeanVal")
        el = time.perf_counter() - t0
        A, B, C, D = (np.asarray(sys_.A), np.asarray(sys_.B), np.asarray(sys_.C), np.asarray(sys_.D))
        res[f"sippy_{method}"] = {"fit": validation_fit(A, B, C, D, r_val, y_val, BLOCK_ROWS).tolist(),
                                  "modes": modes(A, d["dt"]), "seconds": el}
    if len(r_est) <= 12_000:  # nfoursid's full SVD builds an N x N matrix
        import pandas as pd
        from nfoursid.nfoursid import NFourSID

        cols_r = [f"r{i}" for i in range(r_est.shape[1])]
        cols_y = [f"y{i}" for i in range(y_est.shape[1])]
        df = pd.DataFrame(np.hstack([r_est - r_est.mean(0), y_est - y_est.mean(0)]), columns=cols_r + cols_y)
        t0 = time.perf_counter()
        nf = NFourSID(df, output_columns=cols_y, input_columns=cols_r, num_block_rows=BLOCK_ROWS)
        nf.subspace_identification()
        ss, _ = nf.system_identification(rank=d["order"])
        el = time.perf_counter() - t0
        res["nfoursid"] = {"fit": validation_fit(ss.a, ss.b, ss.c, ss.d, r_val, y_val, BLOCK_ROWS).tolist(),
                           "modes": modes(ss.a, d["dt"]), "seconds": el}
    return res


def ours(d: dict) -> dict[str, dict]:
    from sysid.subspace import closed_loop_subspace

    res = {}
    n_est = d["est"].stop - (d["est"].start or 0)
    sl = slice(d["est"].start, d["val"].stop)
    r, y = d["r"][sl], d["y"][sl]
    settings = {
        "batch": {"mode": "batch"},  # cva, mode check
        "batch_unchecked": {"mode": "batch", "mode_check": False},
        "batch_refined": {"mode": "batch", "refine": True},
        "batch_feedthrough": {"mode": "batch", "feedthrough": True},
        "auto": {"forgetting": "auto"},  # the stationarity test's choice
        "recursive_f1": {"forgetting": 1.0},
    }
    for name, kw in settings.items():
        t0 = time.perf_counter()
        out = closed_loop_subspace(r, y, dt=d["dt"], order=d["order"], hankel_rows=BLOCK_ROWS,
                                   validation_start=n_est * d["dt"], **kw)
        el = time.perf_counter() - t0
        if out.A.ndim == 2:  # batch: one realisation
            A, B, C, D = out.A, out.B, out.C, out.D
        else:  # recursive: the realisation at the end of the estimation samples
            A, B, C = out.A[n_est - 1], out.B[n_est - 1], out.C[n_est - 1]
            D = np.zeros((C.shape[0], B.shape[1]))
        fit = validation_fit(A, B, C, D, d["r"][d["val"]], d["y"][d["val"]], BLOCK_ROWS)
        res[name] = {"fit": fit.tolist(), "own_fit": np.asarray(out.fit_percent).tolist(),
                     "modes": modes(A, d["dt"]), "seconds": el, "warnings": list(out.warnings)}
        if "stationarity" in out.info:
            st = out.info["stationarity"]
            res[name]["stationarity"] = {k: st[k] for k in ("windows", "max_move", "choice")}
    return res


def mode1_study() -> None:
    """robot_arm, n = 6, M = 20: how well the data pin down mode 1 (0.058 Hz).

    (1) its damping from the batch estimate and from ``refine=True`` on segments of the record (each
    segment estimates alone); (2) on the issue's split (0:600 / 600:1024), the subspace estimate with
    mode 1's damping set to a value (frequency kept, ``B``, initial state, offsets refitted by least
    squares): the simulation error on the estimation samples and the validation fit.
    """
    from sysid.subspace import closed_loop_subspace
    from sysid.subspace.batch import _modal_a, _modal_form, batch_fit, fit_input_response, simulate_lti

    ra = np.loadtxt(DATA / "daisy" / "robot_arm.dat")
    print("robot_arm mode 1 (0.058 Hz) damping by segment (n = 6, M = 20):")
    for a, b in [(0, 600), (600, 1024), (0, 1024), (0, 512), (512, 1024), (200, 800)]:
        row = []
        for refine in (False, True):
            res = closed_loop_subspace(ra[a:b, 0], ra[a:b, 1], dt=1.0, order=6, hankel_rows=BLOCK_ROWS,
                                       mode="batch", refine=refine)
            m1 = min(res.modes, key=lambda md: abs(md["mean_frequency_hz"] - 0.0582))
            row.append(f"{m1['mean_damping_ratio']:.4f}")
        print(f"  {a:>4}:{b:<5} batch {row[0]}  refine=True {row[1]}")
    r, y = ra[:, :1] / ra[:600, :1].std(), ra[:, 1:] / ra[:600, 1:].std()
    Rc = np.ascontiguousarray(r - r[:600].mean(0))
    Yc = np.ascontiguousarray(y - y[:600].mean(0))
    fit = batch_fit(Rc[:600], Yc[:600], 6, BLOCK_ROWS, "cva")
    theta, C, sizes = _modal_form(fit.A, fit.C)
    starts = np.cumsum([0] + sizes[:-1])
    k = min((theta[i + 1], i) for i, sz in zip(starts, sizes, strict=True) if sz == 2)[1]  # slowest pair
    print("mode 1's damping set (0:600 / 600:1024): estimation rms error, validation fit %")
    for z in (0.002, 0.003, 0.004, 0.005, 0.006, 0.008, 0.010, 0.012, 0.015, 0.018):
        th = theta.copy()
        th[k] = np.exp(-z * theta[k + 1] / np.sqrt(1 - z * z))
        A = _modal_a(th, sizes)
        B, x0, off, _ = fit_input_response(A, C, Rc, Yc, 0, 600)
        e = simulate_lti(A, B, C, Rc, x0, 0, 600)[:600] + off - Yc[:600]
        vf = validation_fit(A, B, C, np.zeros((1, 1)), Rc[600:], Yc[600:], BLOCK_ROWS)
        print(f"  damping {z:.3f}: estimation rms {np.sqrt(np.mean(e ** 2)):.4f}  validation fit {vf[0]:.2f}")


def auto_on_simulations() -> None:
    """forgetting="auto" on the paper's simulations (time-varying) and an LTI arm-like loop."""
    from sysid.subspace import closed_loop_subspace
    from sysid.subspace import examples as ex

    cases = {}
    for snr in (None, 30):
        rec = ex.two_link_arm(0, snr=snr)
        cases[f"two-link arm, SNR {snr}"] = (rec.r, rec.y, rec.dt, 4, 20)
    rec = ex.spring_mass(0, snr=50)
    cases["spring-mass, SNR 50"] = (rec.r, rec.y, rec.dt, 4, 60)
    _, _, _, C, F, _, _ = ex._arm_system(200, 0.01)
    A1, B1 = ex._zoh(*ex._arm_continuous(20.0), 0.01)
    rng = np.random.default_rng(0)
    r = rng.standard_normal((10_000, 2))
    y = ex._simulate(np.broadcast_to(A1 - B1 @ F, (10_000, 4, 4)), np.broadcast_to(B1, (10_000, 4, 2)), C, r)
    cases["arm frozen at t = 0 (LTI), SNR 30"] = (r, y + rng.standard_normal(y.shape) * y.std(0) / 30, 0.01,
                                                  4, 20)
    for name, (r, y, dt, n, M) in cases.items():
        t0 = time.process_time()
        out = closed_loop_subspace(r, y, dt=dt, order=n, hankel_rows=M, forgetting="auto")
        st = out.info["stationarity"]
        print(f"  {name:<34} windows {st['windows']}, max move {st['max_move']:.4f}: {st['choice']}"
              f"{'' if st['choice'] == 'batch' else ', forgetting ' + str(st['forgetting'])}"
              f"  ({time.process_time() - t0:.2f} s CPU with the estimate)")


def main() -> None:
    if "--auto" in sys.argv:
        auto_on_simulations()
        return
    if "--mode1" in sys.argv:
        mode1_study()
        return
    run_peers = "--peers" in sys.argv
    figures = {}
    for name, d in datasets().items():
        res = peers(d) if run_peers else ours(d)
        figures[name] = res
        print(f"{name}: order {d['order']}, {BLOCK_ROWS} block rows, estimation "
              f"{d['est'].start}:{d['est'].stop}, validation {d['val'].start}:{d['val'].stop}")
        for k, v in res.items():
            ms = ", ".join(f"{f:.4g} Hz/{z:.3g}" for f, z in v["modes"])
            print(f"  {k:<14} fit {np.round(v['fit'], 1)}  {v['seconds']:.2f} s  modes {ms}")
            if "stationarity" in v:
                print(f"      stationarity test: {v['stationarity']}")
            for w in v.get("warnings", []):
                print(f"      warning: {w[:150]}")
    if "--json" in sys.argv:
        Path(sys.argv[sys.argv.index("--json") + 1]).write_text(json.dumps(figures, indent=1))


if __name__ == "__main__":
    main()
