"""Input delay (dead time) estimation, as MATLAB's ``delayest`` does it.

Rule: for every candidate delay ``nk = 0..max_delay`` fit the low-order ARX model
``A(q^-1) y(t) = B(q^-1) u(t - nk) + e(t)`` (``na`` poles, ``nb`` coefficients; ``delayest``'s defaults
``na = nb = 2``) by least squares on one common sample range ``t = t0..N-1``,
``t0 = max(na, max_delay + nb - 1)``, so every candidate is scored on the same equations; the estimate is
the ``nk`` of the smallest loss. A dead time the low-order model cannot place shows as a flat loss curve;
the result keeps every candidate's loss so a caller can look.

With several inputs each input's delay is estimated with the others' regressors included at their own
current estimates (two passes of coordinate descent from the single-input estimates).

The regressor of all candidates is built once (``N x (na + max_delay + nb)``); each candidate is a solve
of a sub-block of its Gram matrix.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg

from sysid._jsonable import jsonable
from sysid._validation import integer, signal, signal_2d

__all__ = ["DelayEstimate", "estimate_delay"]


@dataclass(frozen=True, eq=False)
class DelayEstimate:
    """Estimated input delay(s) with the loss of every candidate.

    Attributes
    ----------
    delays : tuple of int
        Estimated ``nk`` per input.
    candidates : ndarray of int
        ``0..max_delay``.
    losses : ndarray
        ``(n_inputs, max_delay + 1)``: mean squared one-step error of the ARX(na, nb, nk) fit per candidate
        (in units of the output's RMS, the other inputs at their estimates).
    na, nb : int
        Orders of the scoring model.
    rule : str
        The rule, in words.
    """

    delays: tuple
    candidates: np.ndarray
    losses: np.ndarray
    na: int
    nb: int
    rule: str

    def to_dict(self) -> dict:
        """JSON-ready summary."""
        return jsonable({"delays": list(self.delays), "candidates": self.candidates, "losses": self.losses,
                         "na": self.na, "nb": self.nb, "rule": self.rule})


def estimate_delay(u, y, *, max_delay: int = 30, na: int = 2, nb: int = 2) -> DelayEstimate:
    """Estimate the input delay of each input (``delayest``: the ARX(na, nb, nk) loss minimised over nk).

    Parameters
    ----------
    u : array_like, shape (N,) or (N, n_inputs)
        Input record(s); means are removed.
    y : array_like, shape (N,)
        Output record; its mean is removed.
    max_delay : int
        Largest candidate delay in samples.
    na, nb : int
        Orders of the scoring model (``na >= 0``, ``nb >= 1``).

    Returns
    -------
    DelayEstimate
    """
    y = signal("y", y)
    U = signal_2d("u", u, y.size).T  # (k, N)
    max_delay = integer("max_delay", max_delay, minimum=0)
    na = integer("na", na, minimum=0)
    nb = integer("nb", nb, minimum=1)
    k, N = U.shape
    t0 = max(na, max_delay + nb - 1)
    if N - t0 < 4 * (na + k * nb) + 1:
        raise ValueError(f"the record is too short to estimate a delay up to max_delay={max_delay}: "
                         f"{N} samples, need at least {t0 + 4 * (na + k * nb) + 1}")
    yd = y - y.mean()
    sy = float(np.sqrt(np.mean(yd**2))) or 1.0
    yd = yd / sy
    Ud = U - U.mean(axis=1, keepdims=True)
    Ud = Ud / np.where(np.std(Ud, axis=1, keepdims=True) > 0, np.std(Ud, axis=1, keepdims=True), 1.0)
    L = max_delay + nb  # input lags 0..L-1 per input
    cols = [-yd[t0 - i : N - i] for i in range(1, na + 1)]
    for i in range(k):
        cols += [Ud[i, t0 - j : N - j] for j in range(L)]
    Z = np.column_stack(cols + [yd[t0:]])
    G = Z.T @ Z
    M = N - t0
    target = G.shape[0] - 1

    def loss(delays: dict) -> float:
        """LS loss of the ARX model with the inputs in ``delays`` (input -> nk) only."""
        idx = list(range(na)) + [na + i * L + d + j for i, d in delays.items() for j in range(nb)]
        Gs, g = G[np.ix_(idx, idx)], G[idx, target]
        th = scipy.linalg.lstsq(Gs, g, check_finite=False)[0]
        return float(max(G[target, target] - g @ th, 0.0) / M)

    cand = np.arange(max_delay + 1)
    losses = np.full((k, cand.size), np.nan)
    est = [0] * k
    for p in range(1 if k == 1 else 3):  # single-input estimates, then two passes with the others included
        for i in range(k):
            for d in cand:
                trial = {i: int(d)} if p == 0 else {j: (int(d) if j == i else est[j]) for j in range(k)}
                losses[i, d] = loss(trial)
            est[i] = int(cand[np.argmin(losses[i])])
    rule = (f"the delay nk in 0..{max_delay} of the smallest least-squares loss of ARX(na={na}, nb={nb}, nk) "
            f"on samples {t0}..{N - 1} (MATLAB delayest)")
    return DelayEstimate(delays=tuple(est), candidates=cand, losses=losses, na=na, nb=nb, rule=rule)
