"""Recursive closed-loop subspace identification of time-varying systems (Ni, Tan & Wu, paper 002).

``closed_loop_subspace(r, y, dt=..., order=..., hankel_rows=...)`` tracks, sample by sample, the
state-space model ``{A(k), B(k), C(k)}`` of the closed loop ``r -> y`` (``A_cl(k) = A(k) - B(k) F C(k)``)
and its pseudo-modal frequencies and damping ratios:

1. scale each channel to unit variance (eigenvalues do not depend on the scaling; ``B`` and ``C`` are
   returned in physical units); offsets are absorbed by a constant regressor in the projection;
2. per sample, the Hankel column ending at that sample goes through the recursive projection
   (:mod:`~sysid.subspace.preprocess`, section 1.1) into ``z(k)``;
3. a subspace tracker (:mod:`~sysid.subspace.trackers`: API by default, PAST, FAPI, and ``trend``, a
   PAST that fits a linearly drifting basis and so removes the ``beta / (1 - beta)`` tracking lag)
   updates ``W(k)``;
4. ``A(k)``, ``C(k)``, ``B(k)`` and the modes follow (:mod:`~sysid.subspace.realisation`, section 2);
5. the identified realisation is simulated with the same reference (section 3) for the fit.
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike

from sysid._jsonable import jsonable
from sysid._validation import choice, integer, number, signal_2d, varying
from sysid.modes import modes_from_poles
from sysid.subspace._kernel import initial_state, run_loop, simulate
from sysid.subspace.batch import WEIGHTINGS, BatchSubspaceResult, batch_subspace, stationarity
from sysid.subspace.realisation import matrix_root, track_modes
from sysid.subspace.trackers import TRACKERS

__all__ = ["AUTO_FORGETTING", "FORGET_DISCOUNT", "BatchSubspaceResult", "SubspaceResult",
           "closed_loop_subspace"]

# weight left to the past at a known change point (``forget_at``): 1e-2 measured best on the spring-mass
# (0.05: slow mode 7.7 %, 0.01: 7.1 %, 0.001: the recursions lose their conditioning, > 100 %)
FORGET_DISCOUNT = 1e-2
# forgetting="auto" on a record that fails the stationarity test: the paper's memory (about 50 samples)
AUTO_FORGETTING = 0.98
# the per-sample loop runs in chunks of at least this many samples (at most 20 chunks), reporting progress
PROGRESS_CHUNK = 5_000

_ARRAY_FIELDS = ("time", "frequency_hz", "natural_frequency_hz", "damping_ratio", "A", "B", "C",
                 "basis_change", "simulated_output", "measured_output", "residuals")


@dataclass(frozen=True)
class SubspaceResult:
    """Result of :func:`closed_loop_subspace`.

    Attributes
    ----------
    dt : float
        Sample time, s.
    params : dict
        The effective parameters (defaults filled in).
    time : ndarray, shape (N,)
        Sample times, s (from 0).
    frequency_hz, natural_frequency_hz, damping_ratio : ndarray, shape (N, modes)
        Pseudo-modal damped frequency, natural frequency and damping ratio of the closed loop per
        sample; row ``k`` uses data up to sample ``k``; NaN before ``settled_index`` (and where a
        mode's complex pair is momentarily lost). Modes ordered by mean frequency.
    A, B, C : ndarray, shapes (N, n, n), (N, n, references), (N, outputs, n)
        The realisation per sample, each in the basis of the tracked ``W(k)`` (consecutive bases are
        related by ``basis_change``); zero before the first full Hankel column. ``B`` maps the reference
        ``r`` (the closed loop's input).
    basis_change : ndarray, shape (N, n, n)
        ``T(k) = pinv(W(k)) W(k-1)``: carries a state from the basis of sample ``k-1`` into that of ``k``,
        so the time-varying realisation runs as ``x(k+1) = T(k+1) (A(k) x(k) + B(k) r(k))``,
        ``y(k) = C(k) x(k)`` (as the validation simulation does); the identity before the first column.
    settled_index : int
        First sample with reported modes.
    modes : list of dict
        Per mode: ``mean/min/max_frequency_hz``, ``mean_natural_frequency_hz``, ``mean_damping_ratio``.
    fit_percent : ndarray, shape (outputs,)
        ``100 (1 - |y - y_sim| / |y - mean(y)|)`` per output from the validation start on.
    simulated_output, measured_output, residuals : ndarray, shape (N, outputs)
        The identified model's simulated output (NaN before the validation start), the measured ``y`` and
        their difference.
    feedback : ndarray or None
        The gain ``F`` (references x outputs) of ``u = r - F y``, given or estimated from ``u``.
    open_loop : dict or None
        With ``F``: the plant's pseudo-modes from ``A = A_cl + B F C`` (``frequency_hz``,
        ``natural_frequency_hz``, ``damping_ratio`` arrays and a ``modes`` summary).
    warnings : tuple of str
        What in the data or the settings makes the estimates doubtful, in words a user can act on
        (see :func:`_diagnose`): a Hankel column spanning a few % of the slowest mode's period, modes
        lost on many samples, a poor validation fit, a settling time that eats most of the record.
    """

    dt: float
    params: dict
    time: np.ndarray
    frequency_hz: np.ndarray
    natural_frequency_hz: np.ndarray
    damping_ratio: np.ndarray
    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    basis_change: np.ndarray
    settled_index: int
    modes: list
    fit_percent: np.ndarray
    simulated_output: np.ndarray
    measured_output: np.ndarray
    residuals: np.ndarray
    feedback: np.ndarray | None = None
    open_loop: dict | None = None
    feedback_estimated: bool = False
    info: dict = field(default_factory=dict)
    warnings: tuple[str, ...] = ()

    @property
    def open_loop_frequency_hz(self) -> np.ndarray | None:
        """Open-loop damped frequencies per sample (N x modes), or None."""
        return None if self.open_loop is None else self.open_loop["frequency_hz"]

    @property
    def open_loop_damping_ratio(self) -> np.ndarray | None:
        """Open-loop damping ratios per sample (N x modes), or None."""
        return None if self.open_loop is None else self.open_loop["damping_ratio"]

    def to_dict(self, include_arrays: bool = False) -> dict:
        """JSON-ready document; the per-sample arrays only with ``include_arrays=True``.

        Parameters
        ----------
        include_arrays : bool
            Include the N-long arrays (times, per-sample modes, A/B/C, outputs, residuals).

        Returns
        -------
        dict
        """
        doc: dict = {
            "method": "closed_loop_subspace",
            "dt": self.dt,
            "params": self.params,
            "n_samples": int(self.time.shape[0]),
            "n_modes": int(self.frequency_hz.shape[1]),
            "settled_index": self.settled_index,
            "settled_time_s": self.settled_index * self.dt,
            "modes": self.modes,
            "fit_percent": self.fit_percent,
            "feedback": self.feedback,
            "feedback_estimated": self.feedback_estimated,
            "open_loop": None if self.open_loop is None else {"modes": self.open_loop["modes"]},
            "info": self.info,
            "warnings": list(self.warnings),
        }
        if include_arrays:
            for name in _ARRAY_FIELDS:
                doc[name] = getattr(self, name)
            if self.open_loop is not None:
                doc["open_loop"] = {k: v for k, v in self.open_loop.items()}
        return jsonable(doc)


def _change_points(
    forget_at: ArrayLike | None, N: int, dt: float, M: int
) -> tuple[list[float] | None, np.ndarray]:
    """The checked ``forget_at`` times and the per-sample flags (uint8, length N) of the Hankel columns
    where the past is discounted. A time at or before the first column's end has no past to discount, and
    one within the last sample interval ((N-1) dt, N dt) reaches no column: both flag nothing (later
    times are refused)."""
    cuts = np.zeros(N, dtype=np.uint8)
    if forget_at is None:
        return None, cuts
    values = np.asarray(forget_at, dtype=object)
    if values.ndim > 1:
        raise ValueError(f"forget_at must be a list of times in s; got {forget_at!r}")
    times = [number(f"forget_at[{i}]", t, minimum=0, maximum=N * dt, open_high=True)
             for i, t in enumerate(np.atleast_1d(values))]
    columns = np.ceil(np.asarray(times) / dt - 1e-9).astype(int)
    cuts[columns[(columns > M - 1) & (columns < N)]] = 1
    return times, cuts


def _summary(fd: np.ndarray, fn: np.ndarray, zeta: np.ndarray, start: int) -> list[dict]:
    out = []
    with np.errstate(invalid="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        for j in range(fd.shape[1]):
            f = fd[start:, j]
            ok = np.isfinite(f)
            if not ok.any():
                out.append({"mode": j + 1, "mean_frequency_hz": None, "min_frequency_hz": None,
                            "max_frequency_hz": None, "mean_natural_frequency_hz": None,
                            "mean_damping_ratio": None, "tracked_fraction": 0.0})
                continue
            out.append({
                "mode": j + 1,
                "mean_frequency_hz": float(np.mean(f[ok])),
                "min_frequency_hz": float(np.min(f[ok])),
                "max_frequency_hz": float(np.max(f[ok])),
                "mean_natural_frequency_hz": float(np.nanmean(fn[start:, j])),
                "mean_damping_ratio": float(np.nanmean(zeta[start:, j])),
                "tracked_fraction": float(ok.mean()),
            })
    return out


def _validation_simulation(A: np.ndarray, Bs: np.ndarray, Cs: np.ndarray, T: np.ndarray, Rs: np.ndarray,
                           Ys: np.ndarray, v0: int, M: int) -> np.ndarray:
    """Section 3: the identified realisation driven by the (scaled) reference from sample ``v0`` on.

    The initial state at ``v0`` and the output offsets are fitted by least squares over the first
    ``max(2 M, 4 n)`` samples; the mean output error from ``v0`` on is removed. Returns the simulated
    scaled output (N x outputs); rows before ``v0`` are not meaningful.
    """
    N, m = Ys.shape
    order = A.shape[1]
    L = min(N - v0, max(2 * M, 4 * order))
    forced = simulate(A, Bs, Cs, T, Rs, np.zeros(order), v0, v0 + L, True)[v0:v0 + L]
    free = np.empty((L * m, order))
    for i in range(order):
        e = np.zeros(order)
        e[i] = 1.0
        free[:, i] = simulate(A, Bs, Cs, T, Rs, e, v0, v0 + L, False)[v0:v0 + L].ravel()
    offset = np.kron(np.ones((L, 1)), np.eye(m))  # output offsets are unknowns too
    sol = np.linalg.lstsq(np.hstack([free, offset]), (Ys[v0:v0 + L] - forced).ravel(), rcond=None)[0]
    ysim_s = simulate(A, Bs, Cs, T, Rs, sol[:order], v0, N, True)
    ysim_s[v0:] += (Ys[v0:] - ysim_s[v0:]).mean(axis=0)
    return ysim_s


# warning thresholds of _diagnose
SHORT_WINDOW_FRACTION = 0.05  # Hankel column / slowest mode's period
LOST_FRACTION = 0.1  # share of settled samples without an estimate of a mode
POOR_FIT_PERCENT = 50.0


def _diagnose(modes: list[dict], fit: np.ndarray, unstable: int, validated: int, M: int, dt: float,
              settle: int, N: int) -> tuple[str, ...]:
    """The result's warnings (thresholds above; the spring-mass study in docs/subspace.md is behind the
    first). ``unstable``: samples of the validation run (``validated`` of them) whose ``A(k)`` has an
    eigenvalue outside the unit circle."""
    notes = []
    freqs = [m["mean_frequency_hz"] for m in modes]
    slowest = min((f for f in freqs if f is not None and np.isfinite(f) and f > 0), default=None)
    if slowest and M * dt * slowest < SHORT_WINDOW_FRACTION:
        notes.append(
            f"the Hankel column (hankel_rows x dt = {1e3 * M * dt:.3g} ms) spans "
            f"{100 * M * dt * slowest:.2g} % of the slowest mode's period ({slowest:.3g} Hz): its "
            f"frequency rests on a small curvature of the observability matrix, exact on clean data but "
            f"easily swamped by measurement noise; if the modes scatter, raise hankel_rows or low-pass and "
            f"decimate the record")
    for m in modes:
        if m["tracked_fraction"] < 1 - LOST_FRACTION:
            lost = 100 * (1 - m["tracked_fraction"])
            notes.append(
                f"mode {m['mode']} has no estimate on {lost:.0f} % of the settled samples (its complex "
                f"pair was lost): a longer memory (forgetting), more hankel_rows or a lower order may "
                f"hold it")
    # a diverged simulation leaves a non-finite fit: poor too
    poor = [j for j, f in enumerate(np.atleast_1d(fit)) if not (np.isfinite(f) and f >= POOR_FIT_PERCENT)]
    if poor and unstable:
        notes.append(f"A(k) has an eigenvalue outside the unit circle on {unstable} samples of the "
                     f"validation run ({100 * unstable / max(validated, 1):.1f} %), and the free-run "
                     f"simulation grows there: fit_percent (outputs {poor}) says little about the modal "
                     f"estimates")
    elif poor:
        notes.append(f"the identified model reproduces outputs {poor} poorly (validation fit below "
                     f"{POOR_FIT_PERCENT:.0f} % or not finite): check order, hankel_rows and the excitation "
                     f"of r")
    if settle > N / 2:
        notes.append(f"settling takes {100 * settle / N:.0f} % of the record ({settle} samples, three "
                     f"memories): a shorter memory or a longer record")
    return tuple(notes)


def _feedback_gain(R: np.ndarray, Y: np.ndarray, u: ArrayLike | None,
                   feedback: ArrayLike | None) -> tuple[np.ndarray | None, bool]:
    """The feedback gain ``F`` of ``u = r - F y`` (references x outputs): the given one, or estimated from
    ``u`` by least squares (then the flag is True), or None."""
    nr, m = R.shape[1], Y.shape[1]
    if feedback is not None:
        F = np.asarray(feedback, dtype=float)
        if F.shape != (nr, m) or not np.all(np.isfinite(F)):
            raise ValueError(f"feedback must be a finite ({nr}, {m}) matrix (references x outputs); "
                             f"got shape {F.shape}")
        return F, False
    if u is None:
        return None, False
    U = signal_2d("u", u, R.shape[0])
    if U.shape[1] != nr:
        raise ValueError(f"u must have as many channels as r ({nr}); got {U.shape[1]}")
    Yc = Y - Y.mean(axis=0)
    return np.linalg.lstsq(Yc, (R - R.mean(axis=0)) - (U - U.mean(axis=0)), rcond=None)[0].T, True


def _batch(R: np.ndarray, Y: np.ndarray, *, dt: float, order: int, M: int, weighting: str, mode_check: bool,
           refine: bool, feedthrough: bool, validation_start: float | None, u: ArrayLike | None,
           feedback: ArrayLike | None,
           progress: Callable[[float], None] | None) -> BatchSubspaceResult:
    """``closed_loop_subspace(mode="batch")`` (see :mod:`~sysid.subspace.batch`)."""
    N, nr = R.shape
    m = Y.shape[1]
    v0 = None
    if validation_start is not None:
        t_start = number("validation_start", validation_start, minimum=0, maximum=N * dt, open_high=True)
        v0 = int(round(t_start / dt))
    stop = N if v0 is None else v0
    need = 2 * M + 2 * (nr + m) * M
    if stop < need:
        raise ValueError(f"mode='batch' with hankel_rows={M} needs at least {need} estimation samples "
                         f"(2 M + one Hankel column per row of the past and future); got {stop}"
                         + ("" if v0 is None else " before validation_start"))
    if v0 is not None and N - v0 < max(2 * M, 4 * order):
        raise ValueError(f"validation_start leaves {N - v0} samples; the validation needs at least "
                         f"{max(2 * M, 4 * order)}")
    varying("r", R[:stop])
    varying("y", Y[:stop])
    F, F_est = _feedback_gain(R, Y, u, feedback)
    r_std, y_std = R[:stop].std(axis=0), Y[:stop].std(axis=0)
    Rs, Ys = R / r_std, Y / y_std
    est = batch_subspace(Rs, Ys, dt=dt, order=order, hankel_rows=M, weighting=weighting,
                         mode_check=mode_check, v0=v0, refine=refine, feedthrough=feedthrough,
                         progress=progress)
    if not np.all(np.isfinite(est["A"])) or not np.all(np.isfinite(est["ysim"])):
        raise ValueError("the batch estimate produced non-finite values: the data are singular for this "
                         "order and hankel_rows (check the excitation of r)")
    A = est["A"]
    B = est["B"] / r_std[:, None].T
    C = est["C"] * y_std[:, None]
    D = est["D"] * y_std[:, None] / r_std[None, :]
    ysim = est["ysim"] * y_std
    v = est["v0"]
    resid, fit = _validation_fit(Y, ysim, v)
    open_loop = None
    if F is not None:
        # u = r - F y around y = C x + D r: the plant's B is B (I - F D)^-1 (D = 0: A = A_cl + B F C)
        Bp = np.linalg.solve((np.eye(nr) - F @ D).T, B.T).T
        ol = modes_from_poles(np.linalg.eigvals(A + Bp @ F @ C), dt)
        open_loop = {"modes": [{"mean_frequency_hz": md.frequency_hz,
                                "mean_natural_frequency_hz": md.natural_frequency_hz,
                                "mean_damping_ratio": md.damping_ratio} for md in ol]}
    notes = []
    if est["dropped"]:
        notes.append(f"the mode check dropped {len(est['dropped'])} mode(s) the data do not support "
                     f"(dropped_modes; the order is now {A.shape[0]}): "
                     + "; ".join(f"{d['mean_frequency_hz']:.4g} Hz: {d['reason']}" for d in est["dropped"]))
    if np.abs(np.linalg.eigvals(A)).max(initial=0.0) >= 1.0:
        notes.append("A has an eigenvalue on or outside the unit circle: the model is unstable and its "
                     "free-run simulation grows; lower the order or raise hankel_rows")
    poor = [j for j, f in enumerate(fit) if not (np.isfinite(f) and f >= POOR_FIT_PERCENT)]
    if poor:
        notes.append(f"the identified model reproduces outputs {poor} poorly (validation fit below "
                     f"{POOR_FIT_PERCENT:.0f} % or not finite): check order, hankel_rows and the excitation "
                     f"of r")
    if v0 is None:
        notes.append("no validation_start: the fit is measured on the estimation samples themselves")
    params = {"mode": "batch", "order": order, "hankel_rows": M, "weighting": weighting,
              "mode_check": mode_check, "refine": refine, "feedthrough": feedthrough,
              "validation_start": v * dt if v0 is not None else None}
    return BatchSubspaceResult(
        dt=dt, params=params, A=A, B=B, C=C, modes=est["modes"], dropped_modes=est["dropped"],
        singular_values=est["singular_values"], estimation_stop=est["stop"], validation_start=v,
        fit_percent=fit, time=np.arange(N) * dt, simulated_output=ysim, measured_output=Y, residuals=resid,
        feedback=F, open_loop=open_loop, feedback_estimated=F_est,
        info={"n_references": nr, "n_outputs": m, "n_samples": N, "order_after_check": int(A.shape[0]),
              "output_error_loss": None if est["losses"] is None else
              {"subspace": est["losses"][0], "refined": est["losses"][1]}},
        warnings=tuple(notes), D=D)



def _auto_memory(R: np.ndarray, Y: np.ndarray, *, dt: float, order: int, M: int,
                 validation_start: float | None) -> dict:
    """``forgetting="auto"``: :func:`~sysid.subspace.batch.stationarity` on the estimation samples, with
    the memory it leads to (``choice``)."""
    N = R.shape[0]
    stop = N
    if validation_start is not None:
        stop = int(round(number("validation_start", validation_start, minimum=0, maximum=N * dt,
                                open_high=True) / dt))
    varying("r", R[:max(stop, 2)])
    varying("y", Y[:max(stop, 2)])
    Rs, Ys = R[:stop] / R[:stop].std(axis=0), Y[:stop] / Y[:stop].std(axis=0)
    test = stationarity(Rs, Ys, dt=dt, order=order, hankel_rows=M)
    test["choice"] = ("recursive" if test["stationary"] is False else "batch")
    if test["stationary"] is False:
        test["forgetting"] = AUTO_FORGETTING
    return test


def _validation_fit(Y: np.ndarray, ysim: np.ndarray, v0: int) -> tuple[np.ndarray, np.ndarray]:
    """Residuals and NRMSE fit per output (MATLAB ``compare``) of the simulation from sample ``v0`` on.

    ``ysim`` is set to NaN before ``v0`` in place (those samples are not part of the validation).
    """
    ysim[:v0] = np.nan
    resid = Y - ysim
    spread = np.linalg.norm(Y[v0:] - Y[v0:].mean(axis=0), axis=0)
    return resid, 100.0 * (1.0 - np.linalg.norm(resid[v0:], axis=0) / spread)

def closed_loop_subspace(
    r: ArrayLike, y: ArrayLike, *, dt: float, order: int, hankel_rows: int, forgetting: float | str = 0.98,
    tracker: str = "api", u: ArrayLike | None = None, feedback: ArrayLike | None = None,
    projection_forgetting: float | None = None, b_route: str = "auto",
    validation_start: float | None = None, shift: int = 1, jump_detection: float | None = None,
    fast_forgetting: float | None = None, horizon: float = 0.0, forget_at: ArrayLike | None = None,
    mode: str = "recursive", weighting: str = "cva", mode_check: bool = True, refine: bool = False,
    feedthrough: bool = True,
    progress: Callable[[float], None] | None = None,
) -> SubspaceResult | BatchSubspaceResult:
    """Track the state-space model and pseudo-modes of a time-varying closed loop, sample by sample.

    Parameters
    ----------
    r : array_like, shape (N,) or (N, references)
        Measured reference (the closed loop's input).
    y : array_like, shape (N,) or (N, outputs)
        Measured output.
    dt : float
        Sample time, s.
    order : int
        State dimension ``n`` (twice the number of oscillatory modes).
    hankel_rows : int
        Block rows ``M`` of the Hankel columns; ``outputs * hankel_rows`` must exceed ``order``.
    forgetting : float or "auto"
        Forgetting factor ``beta`` of the subspace tracker, in (0, 1]; memory ``~1 / (1 - beta)``
        samples. ``"auto"``: the memory is chosen by a stationarity test on the estimation samples (those
        before ``validation_start``, or all; :func:`~sysid.subspace.batch.stationarity`: the batch modes of
        up to 4 windows against the whole part's, within 5 % in the s-plane): a stationary record (or one
        too short to cut into windows) gets the batch estimate (as ``mode="batch"``, with ``weighting``,
        ``mode_check`` and ``refine``; a :class:`BatchSubspaceResult`), a time-varying one the recursive
        tracker with ``AUTO_FORGETTING`` (0.98). The test is in ``info["stationarity"]``.
        With API/PAST/FAPI the estimates of a drifting system trail the truth by about
        ``beta / (1 - beta) + (M - 1) / 2 + 2 + (r M + 1) / 2 + 13`` samples (window centre, average of
        the shift invariance over the Hankel column, finite-memory projection, mixture of rotating
        subspaces: measured on the two-link arm, ~95 samples at beta = 0.98, M = 20; see
        docs/subspace.md and ``bench/subspace.py lag``).
    tracker : {"api", "past", "fapi", "trend"}
        Subspace tracker. ``trend`` (PAST with a linearly drifting basis, see
        :mod:`~sysid.subspace.trackers`) removes the window-centre part of the lag (on the arm: lag
        ~95 -> ~30 samples, w_d1 MAPE 1.7 -> 0.65 % noise-free) at the price of noise (the end point of
        a linear fit: damping MAPE about 1.5 times API's at SNR 30) and about twice the time a sample.
    horizon : float
        With ``tracker="trend"`` only: samples ahead the tracked basis is extrapolated along its fitted
        drift before the realisation (``W0 + horizon W1``), to compensate the lag that comes after the
        tracker (Hankel column centre ``(M - 1)/2`` and the projection, ~30 samples on the arm at
        M = 20). Default 0 (the basis at sample k). On the arm ``horizon`` about ``M`` removes most of
        what is left of the lag (docs/subspace.md).
    u : array_like, shape (N, references), optional
        Measured plant input; with it ``F`` is estimated from ``u = r - F y`` (least squares) and the
        open-loop modes are reported.
    feedback : array_like, shape (references, outputs), optional
        Known gain ``F``; used instead of estimating it.
    projection_forgetting : float, optional
        Forgetting factor of the recursive projection (section 1.1) and of the direct ``B`` fit;
        default ``forgetting``.
    b_route : {"auto", "markov", "direct"}
        How ``B(k)`` is found (see :mod:`~sysid.subspace.realisation`); ``auto`` is ``direct`` when
        ``outputs >= order``.
    shift : int
        Block-row shift of the shift invariance: ``1`` is eq 10; ``d > 1`` estimates ``A^d`` from ``W``
        without its last/first ``d`` block rows and takes the principal root, much better conditioned
        when the sampling is far faster than the modes (needs ``outputs * (hankel_rows - d) >= order``
        and every mode below ``1 / (2 d dt)`` Hz).
    jump_detection : float, optional
        Off by default (the paper's fixed forgetting). A threshold ``kappa`` (e.g. 4): when the energy of
        ``z(k)`` outside the tracked subspace (short average) exceeds ``kappa`` times its long-run level,
        the dynamics have jumped, and projection and tracker forget with ``fast_forgetting`` for three of
        its memories. For abrupt changes under long (noise-averaging) memories.
    fast_forgetting : float, optional
        Forgetting used after a detected jump; default ``1 - 4 (1 - forgetting)``, at most 0.9.
    forget_at : array_like of float, optional
        Known change points, s from the first sample (e.g. a configuration switch the rig logged): at the
        first Hankel column ending at or after each, every recursion (projection, tracker, direct-B fit)
        discounts everything before it to ``FORGET_DISCOUNT`` (1 %) of its weight and starts again from the
        current basis, so the new dynamics are followed without a straddling memory. Times before the
        first column's end or within the last sample interval change nothing; later ones are refused.
        On the spring-mass at SNR 50 (jumps known) the slow mode's MAPE falls from 10.7 to 7.2 %, the
        fast mode's rises from 0.9 to 1.2 % (each restart costs it a transient; docs/subspace.md).
    validation_start : float, optional
        Time (s from the first sample) where the validation simulation starts; default (and at the
        earliest) the settled time. The initial state there is fitted by least squares.
    mode : {"recursive", "batch"}
        ``recursive`` (default): the paper's per-sample tracking. ``batch``: one time-invariant estimate
        from the whole record (or the samples before ``validation_start``), the batch-quality answer for
        time-invariant data (:mod:`~sysid.subspace.batch`: the projection without forgetting, past
        instruments, ``weighting``, ``B`` by output-error least squares); the tracking parameters
        (forgetting, tracker, ...) do not apply. Returns a :class:`BatchSubspaceResult`.
    weighting : {"cva", "n4sid"}
        ``mode="batch"`` only: the weighting of the SVD.
    mode_check : bool
        ``mode="batch"`` only (default True): drop the modes the data do not support (found again with
        1.5x the Hankel rows, not negligible in the simulated output; :func:`~sysid.subspace.batch.
        mode_support`) and refit; the dropped modes are listed with the reason.
    refine : bool
        ``mode="batch"`` only (default False): finish with an output-error refinement of the poles and
        ``C`` (:func:`~sysid.subspace.batch.refine_output_error`; ``B``, initial state and offsets solved
        linearly at each step), started from the subspace estimate and kept only if it lowers the
        simulation error of every output on the last 20 % of the estimation samples, held out.
        Measured with ``feedthrough`` (the default): CD player arm 69.5 / 78.6 -> 72.4 / 83.3 %; on
        robot_arm, Silverbox and the cart-pole it is refused (the held-out error does not fall). Without
        ``feedthrough``: robot_arm 92.6 -> 96.5 %, but the CD player arm's first output 64.3 -> -7.5 %
        (docs/subspace.md). Opt-in (2-3 s more on these records).
    feedthrough : bool
        ``mode="batch"`` only (default True): fit a direct term ``D`` of ``y = C x + D r`` with ``B``
        (output-error least squares; returned as ``D``). Measured validation fits without / with it
        (docs/subspace.md): robot_arm 92.6 -> 96.3 %, CD player arm 64.3 / 74.3 -> 69.5 / 78.6 % (SIPPY
        N4SID 67.3 / 77.7, nfoursid 66.3 / 78.4), cart-pole -107 / 96.2 -> 99.7 / 96.3 %, Silverbox
        85.9 % either way; with ``D = 0`` in truth it fits a ``D`` near zero.
    progress : callable, optional
        Called with the fraction of samples tracked so far (0-1], after each chunk of the per-sample
        loop (at most 20 calls; the modes and the validation simulation that follow take a few % more).

    Returns
    -------
    SubspaceResult

    Raises
    ------
    ValueError
        On inconsistent shapes, non-finite or constant channels, or parameters out of range.
    """
    dt = number("dt", dt, minimum=0, open_low=True)
    R = signal_2d("r", r)
    N, nr = R.shape
    Y = signal_2d("y", y, N)
    m = Y.shape[1]
    order = integer("order", order, minimum=1)
    M = integer("hankel_rows", hankel_rows, minimum=2)
    if m * (M - 1) < order:
        raise ValueError(f"outputs * (hankel_rows - 1) = {m * (M - 1)} must be at least order = {order} "
                         f"(shift invariance needs it): raise hankel_rows")
    shift = integer("shift", shift, minimum=1, maximum=M - 1)
    if m * (M - shift) < order:
        raise ValueError(f"outputs * (hankel_rows - shift) = {m * (M - shift)} must be at least order = "
                         f"{order}: lower shift or raise hankel_rows")
    choice("mode", mode, ("recursive", "batch"))
    choice("weighting", weighting, WEIGHTINGS)
    auto = None
    if isinstance(forgetting, str):
        if forgetting != "auto":
            raise ValueError(f"forgetting must be a number in (0, 1] or 'auto'; got {forgetting!r}")
        if mode == "batch":  # the tracking parameters do not apply
            forgetting = AUTO_FORGETTING
        else:
            auto = _auto_memory(R, Y, dt=dt, order=order, M=M, validation_start=validation_start)
        if auto is not None and auto["stationary"] is not False:
            res = _batch(R, Y, dt=dt, order=order, M=M, weighting=weighting, mode_check=bool(mode_check),
                         refine=bool(refine), feedthrough=bool(feedthrough),
                         validation_start=validation_start, u=u, feedback=feedback, progress=progress)
            notes = () if auto["stationary"] is not None else (
                f"forgetting='auto': the estimation part is too short to cut into two windows of "
                f"{2 * (2 * M + 2 * (nr + m) * M)} samples for the stationarity test; treated as "
                f"time-invariant (mode='batch')",)
            return dataclasses.replace(res, params=res.params | {"forgetting": "auto"},
                                       info=res.info | {"stationarity": auto}, warnings=res.warnings + notes)
        forgetting = AUTO_FORGETTING
    forgetting = number("forgetting", forgetting, minimum=0, maximum=1, open_low=True)
    lam = forgetting if projection_forgetting is None else number(
        "projection_forgetting", projection_forgetting, minimum=0, maximum=1, open_low=True)
    kappa = 0.0 if jump_detection is None else number("jump_detection", jump_detection, minimum=1,
                                                      open_low=True)
    bf = min(0.9, 1 - 4 * (1 - forgetting)) if fast_forgetting is None else number(
        "fast_forgetting", fast_forgetting, minimum=0, maximum=1, open_low=True)
    if mode == "batch":
        return _batch(R, Y, dt=dt, order=order, M=M, weighting=weighting, mode_check=bool(mode_check),
                      refine=bool(refine), feedthrough=bool(feedthrough),
                      validation_start=validation_start, u=u, feedback=feedback, progress=progress)
    choice("tracker", tracker, tuple(TRACKERS))
    horizon = number("horizon", horizon, minimum=0, maximum=N)
    if horizon and tracker != "trend":
        raise ValueError(f"horizon needs tracker='trend' (the only tracker that fits a drift); got "
                         f"tracker={tracker!r}")
    forget_times, cuts = _change_points(forget_at, N, dt, M)
    choice("b_route", b_route, ("auto", "markov", "direct"))
    direct = (m >= order) if b_route == "auto" else (b_route == "direct")
    if direct and m < order:
        raise ValueError(f"b_route='direct' needs outputs >= order ({m} < {order})")
    memory = 1.0 / (1.0 - forgetting) if forgetting < 1 else N / 10
    memory_p = 1.0 / (1.0 - lam) if lam < 1 else N / 10
    # settled: three memories of the slower recursion, and five times the projection's dimension
    settle = int(M - 1 + math.ceil(max(3 * max(memory, memory_p), 5 * (nr * M + 1))))
    if settle + 2 * M > N:
        raise ValueError(f"{N} samples are too few: hankel_rows={M} and forgetting={forgetting} need the "
                         f"first {settle} samples to settle; give at least {settle + 2 * M}")
    varying("r", R)
    varying("y", Y)
    r_std, y_std = R.std(axis=0), Y.std(axis=0)
    Rs = np.ascontiguousarray(R / r_std)
    Ys = np.ascontiguousarray(Y / y_std)

    F, F_est = _feedback_gain(R, Y, u, feedback)

    A = np.zeros((N, order, order))
    Bs = np.zeros((N, order, nr))
    Cs = np.zeros((N, m, order))
    T = np.zeros((N, order, order))
    T[:] = np.eye(order)
    rflat, yflat = Rs.ravel(), Ys.ravel()
    state = initial_state(nr, m, M, order, 1e-3)
    chunk = max(PROGRESS_CHUNK, -(-(N - M + 1) // 20))  # at most 20 chunks
    for start in range(M - 1, N, chunk):
        stop = min(N, start + chunk)
        run_loop(rflat, yflat, start, stop, nr, m, M, order, forgetting, lam, TRACKERS[tracker],
                 bool(direct), shift, bf, kappa, settle, horizon, cuts, FORGET_DISCOUNT, state, A, Bs, Cs, T)
        if progress is not None:
            progress(stop / N)
    if shift > 1:
        A[M - 1:] = matrix_root(A[M - 1:], shift)
    if not (np.all(np.isfinite(A)) and np.all(np.isfinite(Bs)) and np.all(np.isfinite(Cs))):
        raise ValueError("the recursion produced non-finite values: the data are singular for this order "
                         "and hankel_rows (check the excitation of r)")

    n_modes = order // 2
    poles = np.full((N, order), np.nan + 0j)
    poles[settle:] = np.linalg.eigvals(A[settle:])
    fd, fn, zeta = track_modes(poles, dt, n_modes, settle)

    # validation (section 3): same input, initial state by least squares over the first samples
    v0 = settle
    if validation_start is not None:
        t_start = number("validation_start", validation_start, minimum=0, maximum=(N - 2 * M) * dt,
                         open_high=True)
        v0 = max(settle, int(round(t_start / dt)))
    ysim = _validation_simulation(A, Bs, Cs, T, Rs, Ys, v0, M) * y_std
    resid, fit = _validation_fit(Y, ysim, v0)

    B = Bs / r_std[None, None, :]
    C = Cs * y_std[None, :, None]

    open_loop = None
    if F is not None:
        Aol = A[settle:] + B[settle:] @ F @ C[settle:]
        p_ol = np.full((N, order), np.nan + 0j)
        p_ol[settle:] = np.linalg.eigvals(Aol)
        ofd, ofn, oz = track_modes(p_ol, dt, n_modes, settle)
        open_loop = {"frequency_hz": ofd, "natural_frequency_hz": ofn, "damping_ratio": oz,
                     "modes": _summary(ofd, ofn, oz, settle)}

    params = {"order": order, "hankel_rows": M, "forgetting": forgetting, "tracker": tracker,
              "projection_forgetting": lam, "b_route": "direct" if direct else "markov",
              "validation_start": v0 * dt, "shift": shift,
              "jump_detection": jump_detection, "fast_forgetting": bf if jump_detection is not None else None,
              "horizon": horizon,
              "forget_at": forget_times} | ({} if auto is None else {"forgetting_choice": "auto"})
    summary = _summary(fd, fn, zeta, settle)
    return SubspaceResult(
        dt=dt, params=params, time=np.arange(N) * dt, frequency_hz=fd,
        natural_frequency_hz=fn, damping_ratio=zeta, A=A, B=B, C=C, basis_change=T, settled_index=settle,
        modes=summary, fit_percent=fit, simulated_output=ysim, measured_output=Y,
        residuals=resid, feedback=F, open_loop=open_loop, feedback_estimated=F_est,
        info={"n_references": nr, "n_outputs": m, "n_samples": N}
        | ({} if auto is None else {"stationarity": auto}),
        warnings=_diagnose(summary, fit, int(np.sum(np.abs(poles[v0:]).max(axis=1) > 1.0)), N - v0, M, dt,
                           settle, N),
    )
