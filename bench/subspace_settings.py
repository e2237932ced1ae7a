"""Accuracy of closed_loop_subspace settings on the two-link arm: 20-trial MAPE against the 5x target.

Each argument is a JSON object of keyword arguments for ``sysid.closed_loop_subspace`` (order 4 is fixed;
``hankel_rows`` defaults to 20, ``forgetting`` to 0.98). With ``--average`` the settings form one ensemble:
the tracked modes of their runs are averaged sample by sample before the MAPE (docs/subspace.md,
"Paper acceptance": M = 15 / 20 / 25). For each setting and SNR (none, 100, 50, 30) it
prints the mean MAPE % of w_d1, zeta1, w_d2, zeta2 over the trials (after the first 5 % of samples) and
the ratio to the target (the paper's Table 2 / 5; a ratio above 1 misses). This is the grid of
docs/subspace.md ("Paper acceptance"); the acceptance test (sysid/tests/test_subspace.py) checks three
settings.

Run: OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/subspace_settings.py \\
        '{"tracker": "trend", "forgetting": 0.9875, "projection_forgetting": 0.97, "horizon": 21}' [more ...]
     (about 40 s a setting; --trials K for fewer trials; no argument: the tuned trend setting)
"""

from __future__ import annotations

import argparse
import json
import os
import warnings

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from sysid.subspace import closed_loop_subspace  # noqa: E402
from sysid.subspace import examples as ex  # noqa: E402

# the best setting measured (the acceptance test's trend_tuned), run when no setting is given (make bench)
TUNED = {"tracker": "trend", "forgetting": 0.9875, "projection_forgetting": 0.97, "horizon": 21}


def trial_errors(seed: int, snr: float | None, *settings: dict) -> np.ndarray:
    """MAPE % (w_d1, zeta1, w_d2, zeta2) of one seeded arm record after its first 5 % of samples; with
    several settings, of their modes averaged sample by sample."""
    rec = ex.two_link_arm(seed, snr=snr)
    runs = [closed_loop_subspace(rec.r, rec.y, dt=rec.dt, order=4, **({"hankel_rows": 20, "forgetting": 0.98}
                                                                         | setting)) for setting in settings]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # a pair lost in every run: NaN stays NaN
        fd = np.nanmean([res.frequency_hz for res in runs], axis=0)
        zeta = np.nanmean([res.damping_ratio for res in runs], axis=0)
    return rec.modal_mape(fd, zeta)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("settings", nargs="*", type=json.loads, default=[TUNED],
                        help="JSON keyword arguments (default: the tuned trend setting)")
    parser.add_argument("--trials", type=int, default=20)
    parser.add_argument("--average", action="store_true", help="average the modes of all the settings")
    args = parser.parse_args()
    groups = [args.settings] if args.average else [[setting] for setting in args.settings]
    for group in groups:
        print(" + ".join(json.dumps(setting) for setting in group))
        worst = 0.0
        for snr in (None, 100, 50, 30):
            errs = np.array([trial_errors(seed, snr, *group) for seed in range(args.trials)])
            mean = errs.mean(axis=0)
            ratio = mean / (np.array(ex.PAPER_TABLE2[snr]) / 5)
            worst = max(worst, float(ratio.max()))
            print(f"  SNR {snr!s:>4}: mean {np.round(mean, 3)}  ratio to target {np.round(ratio, 2)}  "
                  f"worst trial {np.round(errs.max(axis=0), 2)}")
        print(f"  largest ratio {worst:.3f} ({'all targets met' if worst <= 1 else 'misses'})")


if __name__ == "__main__":
    main()
