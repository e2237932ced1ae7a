"""Spring-mass at SNR 50 (issue 6's 5 % target): slow/fast mode MAPE of closed_loop_subspace settings.

For each setting it prints the mean over seeds of the MAPE % of the two damped frequencies after the
first 5 % of samples, and the fraction of samples with a tracked estimate. The rows with ``forget_at``
give the tracker the true jump times: no jump detector can know them better, so those rows bound what
any detector could reach with that setting. ``decimate`` rows run the tracker on the record low-passed
(causal 6th-order Butterworth at 0.8 of the new Nyquist frequency) and decimated by 10, holding each
estimate for the 10 samples it covers. docs/subspace.md ("Paper acceptance") quotes this run.

Run: OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/subspace_spring.py [--seeds K]   (about 2 min)
"""

from __future__ import annotations

import argparse
import os
from dataclasses import replace

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402
from scipy import signal  # noqa: E402

from sysid.subspace import closed_loop_subspace  # noqa: E402
from sysid.subspace import examples as ex  # noqa: E402

JUMPS = list(ex.SPRING_MASS_JUMPS)
SETTINGS = [  # (label, decimation, keyword arguments)
    ("M 60, beta 0.998 (the test's setting)", 1, {"hankel_rows": 60, "forgetting": 0.998}),
    ("  + forget_at the jumps", 1, {"hankel_rows": 60, "forgetting": 0.998, "forget_at": JUMPS}),
    ("M 60, beta 0.999", 1, {"hankel_rows": 60, "forgetting": 0.999}),
    ("  + forget_at the jumps", 1, {"hankel_rows": 60, "forgetting": 0.999, "forget_at": JUMPS}),
    ("M 100, beta 0.998, projection 0.9995 + forget_at", 1,
     {"hankel_rows": 100, "forgetting": 0.998, "projection_forgetting": 0.9995, "forget_at": JUMPS}),
    ("M 150, beta 0.998, projection 0.999", 1,
     {"hankel_rows": 150, "forgetting": 0.998, "projection_forgetting": 0.999}),
    ("decimate 10, M 10, beta 0.99", 10, {"hankel_rows": 10, "forgetting": 0.99}),
    ("  + forget_at the jumps", 10, {"hankel_rows": 10, "forgetting": 0.99, "forget_at": JUMPS}),
]


def decimated(rec: ex.ClosedLoopRecord, d: int) -> ex.ClosedLoopRecord:
    """The record low-passed by a causal Butterworth filter and sampled every ``d``-th sample."""
    sos = signal.butter(6, 0.8 / d, output="sos")
    keep = slice(d - 1, None, d)
    r = signal.sosfilt(sos, rec.r, axis=0)[keep]
    return replace(rec, r=r, y=signal.sosfilt(sos, rec.y, axis=0)[keep], dt=rec.dt * d)


def slow_fast_mape(seed: int, d: int, kwargs: dict) -> tuple[np.ndarray, np.ndarray]:
    """MAPE % of the two damped frequencies (nanmean after 5 %) and the tracked fractions."""
    rec = ex.spring_mass(seed, snr=50)
    run = rec if d == 1 else decimated(rec, d)
    fd = closed_loop_subspace(run.r, run.y, dt=run.dt, order=4, **kwargs).frequency_hz
    if d > 1:  # estimate j covers full-rate samples j d + d - 1 ... j d + 2 d - 2
        held = np.full((len(rec.r), fd.shape[1]), np.nan)
        held[d - 1:] = np.repeat(fd, d, axis=0)[:len(rec.r) - d + 1]
        fd = held
    truth, _ = rec.true_modes()
    s = len(rec.r) // 20
    with np.errstate(invalid="ignore"):
        err = 100 * np.abs(fd[s:] - truth[s:]) / truth[s:]
    return np.nanmean(err, axis=0), np.isfinite(fd[s:]).mean(axis=0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=3)
    args = parser.parse_args()
    print(f"spring-mass SNR 50, mean of {args.seeds} seeds: MAPE % slow / fast mode, tracked fraction")
    for label, d, kwargs in SETTINGS:
        runs = [slow_fast_mape(seed, d, kwargs) for seed in range(args.seeds)]
        mape = np.mean([m for m, _ in runs], axis=0)
        tracked = np.mean([t for _, t in runs], axis=0)
        print(f"  {label:<50} {mape[0]:6.2f} / {mape[1]:5.2f}   tracked {tracked.min():.2f}")
    print("target (issue 6): 5 % on both modes")


if __name__ == "__main__":
    main()
