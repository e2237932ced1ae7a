"""Judging a model on data it was not fitted to (MATLAB's ``compare`` and ``resid``).

:func:`validate` runs a model on a validation record and reports

- the simulation fit, NRMSE as ``compare`` defines it: ``100 (1 - ||y - y_sim|| / ||y - mean(y)||)``,
  the simulation started from rest at the model's operating point (``nan`` when it diverges);
- the ``k``-step-ahead prediction fit (same formula with ``y_hat(t | t - k)``);
- the residual whiteness (Ljung-Box) and residual/input cross-correlation tests of the one-step residuals;
- the arrays behind the curves ``compare`` (measured, simulated, predicted) and ``validation_residuals``.

Any model with ``simulate(u)`` works; ``predict(u, y, k)`` and ``one_step_residuals(u, y)`` are used when
the model has them (:class:`sysid.arx.ArxModel` and its subclasses), otherwise the residual is the
simulation error. ``scipy.signal.lti`` / ``dlti`` systems (e.g. the LP check's continuous models) are
simulated with ``lsim`` / ``dlsim`` from rest; :class:`ContinuousModel` adds an operating point.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.signal
import scipy.stats

from sysid._jsonable import jsonable
from sysid._validation import integer, number, signal, signal_2d
from sysid.arx import simulation_fit_percent
from sysid.correlation import residual_tests_inputs

__all__ = ["ContinuousModel", "ValidationResult", "split_record", "validate"]


@dataclass(frozen=True, eq=False)
class ValidationResult:
    """How a model does on a validation record.

    Attributes
    ----------
    fit_percent : float
        Simulation (NRMSE) fit in %, ``nan`` when the simulation diverges.
    prediction_fit_percent : float
        ``k``-step-ahead prediction fit in % (``nan`` if the model cannot predict).
    horizon : int
        ``k``.
    n_samples : int
        Validation samples.
    whiteness, cross_correlation : dict
        Ljung-Box test and residual/input test (as in :class:`sysid.arx.ArxFit`) of the one-step residuals.
    residual_rms : float
        RMS of the one-step residuals.
    time, measured, simulated, predicted : ndarray
        The ``compare`` curve.
    residual_time, residuals : ndarray
        The ``validation_residuals`` curve.
    warnings : tuple of str
        Plain-language cautions (a diverging simulation, failed tests).
    """

    fit_percent: float
    prediction_fit_percent: float
    horizon: int
    n_samples: int
    whiteness: dict
    cross_correlation: dict
    residual_rms: float
    time: np.ndarray
    measured: np.ndarray
    simulated: np.ndarray
    predicted: np.ndarray
    residual_time: np.ndarray
    residuals: np.ndarray
    warnings: tuple = ()

    def to_dict(self) -> dict:
        """JSON-ready summary (the arrays are the curves)."""
        return jsonable({
            "fit_percent": self.fit_percent,
            "prediction_fit_percent": self.prediction_fit_percent,
            "prediction_horizon": self.horizon,
            "n_samples": self.n_samples,
            "whiteness": self.whiteness,
            "cross_correlation": self.cross_correlation,
            "residual_rms": self.residual_rms,
            "warnings": list(self.warnings),
        })

    def curves(self) -> dict:
        """``compare`` and ``validation_residuals`` in the service's curve shape."""
        return {
            "compare": {"name": "compare", "x_label": "time", "x": self.time,
                        "series": {"measured": self.measured, "simulated": self.simulated,
                                   "predicted": self.predicted},
                        "units": {"time": "s"}},
            "validation_residuals": {"name": "validation_residuals", "x_label": "time",
                                     "x": self.residual_time,
                                     "series": {"residual": self.residuals}, "units": {"time": "s"}},
        }


@dataclass(frozen=True, eq=False)
class ContinuousModel:
    """A continuous-time transfer function ``B(s) / A(s)`` about an operating point, run on a sample grid.

    Attributes
    ----------
    system : scipy.signal.lti
        The transfer function of the deviations.
    dt : float
        Sample time of the records it is run on, in s.
    u_offset, y_offset : float
        Operating point (removed from ``u``, added to the output).
    """

    system: scipy.signal.lti
    dt: float
    u_offset: float = 0.0
    y_offset: float = 0.0

    def simulate(self, u: np.ndarray) -> np.ndarray:
        """Response from rest to ``u`` sampled every ``dt`` (``scipy.signal.lsim``, input held linearly)."""
        u = np.asarray(u, dtype=float)
        t = self.dt * np.arange(u.size)
        y = scipy.signal.lsim(self.system, u - self.u_offset, t)[1]
        return np.asarray(y, dtype=float) + self.y_offset

    def to_tf(self) -> scipy.signal.lti:
        """The transfer function (``num``, ``den`` in descending powers of ``s``)."""
        return self.system


def _simulate(model, u: np.ndarray) -> np.ndarray:
    if isinstance(model, scipy.signal.dlti):
        return np.asarray(scipy.signal.dlsim(model, u)[1]).reshape(-1)
    if isinstance(model, scipy.signal.lti):
        raise TypeError("a continuous scipy.signal.lti model needs the sample times: validate(..., dt=...)")
    return np.asarray(model.simulate(u), dtype=float)


def validate(model, u, y, *, k: int = 1, lags: int = 25, alpha: float = 0.01, t0: float = 0.0,
             dt: float | None = None) -> ValidationResult:
    """Simulation and ``k``-step prediction fit and residual tests of ``model`` on a validation record.

    Parameters
    ----------
    model : ArxModel, scipy.signal.dlti or scipy.signal.lti
        The model (an ``ArxModel`` takes the record in record units: its offsets are put back).
    u : array_like, shape (N,) or (N, n_inputs)
        Validation input.
    y : array_like, shape (N,)
        Validation output.
    k : int
        Prediction horizon of ``prediction_fit_percent``.
    lags : int
        Lags of the residual tests.
    alpha : float
        Significance level of the residual tests.
    t0 : float
        Time of the first sample in s.
    dt : float, optional
        Sample time in s (default: the model's ``dt``; needed for a continuous ``lti``).

    Returns
    -------
    ValidationResult
    """
    y = signal("y", y)
    U = signal_2d("u", u, y.size)
    u_arg = U[:, 0] if U.shape[1] == 1 else U
    k = integer("k", k, minimum=1)
    lags = integer("lags", lags, minimum=1)
    alpha = number("alpha", alpha, minimum=0, maximum=1, open_low=True, open_high=True)
    dt = float(dt if dt is not None else getattr(model, "dt", None) or 1.0)
    N = y.size
    time = t0 + dt * np.arange(N)
    with np.errstate(over="ignore", invalid="ignore"):
        if isinstance(model, scipy.signal.lti):
            y_sim = np.asarray(scipy.signal.lsim(model, u_arg, time - time[0])[1], dtype=float).reshape(-1)
        else:
            y_sim = _simulate(model, u_arg)
        fit = simulation_fit_percent(y, y_sim, diverged_as_nan=True)
        if hasattr(model, "predict") and hasattr(model, "one_step_residuals"):
            y_pred = np.asarray(model.predict(u_arg, y, k), dtype=float)
            pred_fit = simulation_fit_percent(y, y_pred, diverged_as_nan=True)
            e = np.asarray(model.one_step_residuals(u_arg, y), dtype=float)
        else:
            y_pred = np.full(N, np.nan)
            pred_fit = float("nan")
            e = y - y_sim
    k0 = N - e.size
    notes = []
    if not np.isfinite(fit):
        notes.append("the model's simulation diverges on the validation data: no simulation fit is reported")
    if np.all(np.isfinite(e)) and e.size > 4:
        L = int(max(1, min(lags, e.size - 2)))
        du = U[k0:] - U[k0:].mean(axis=0)
        tests = residual_tests_inputs(e, du.T, L, alpha=alpha)
        white, cc = tests["whiteness"], tests["cross_correlation"]
        if not white["passed"]:
            notes.append("the validation residuals are not white (Ljung-Box)")
        if not cc["passed"]:
            notes.append("the validation residuals are correlated with past inputs")
    else:
        white = cc = {"passed": None}
    rms = float(np.sqrt(np.mean(e**2))) if e.size and np.all(np.isfinite(e)) else float("nan")
    return ValidationResult(
        fit_percent=float(fit), prediction_fit_percent=float(pred_fit), horizon=k, n_samples=N,
        whiteness=white, cross_correlation=cc, residual_rms=rms, time=time, measured=y,
        simulated=y_sim, predicted=y_pred, residual_time=time[k0:], residuals=e, warnings=tuple(notes),
    )


def split_record(n_samples: int, *, fraction: float | None = None, start: int | None = None) -> int:
    """First sample of the validation part of a record split in two (estimation first).

    Parameters
    ----------
    n_samples : int
        Record length.
    fraction : float, optional
        Share of the record (the end) used for validation, ``0 < fraction < 1``.
    start : int, optional
        First validation sample instead (``0 < start < n_samples``).

    Returns
    -------
    int
        The split index ``s``: estimation ``0..s-1``, validation ``s..N-1``.
    """
    if (fraction is None) == (start is None):
        raise ValueError("give exactly one of fraction and start")
    if fraction is not None:
        fraction = number("fraction", fraction, minimum=0, maximum=1, open_low=True, open_high=True)
        s = int(round(n_samples * (1.0 - fraction)))
    else:
        s = integer("start", start, minimum=1, maximum=n_samples - 1)
    if not 0 < s < n_samples:
        raise ValueError(f"the split leaves no estimation or no validation samples (split at {s} of "
                         f"{n_samples})")
    return s
