"""The SISO ARX model shape shared by the order sweep and FMLS.

``A(q^-1) y(t) = B(q^-1) u(t - delay) + e(t)`` with (DESIGN.md conventions)

- ``a = [1, a1, ..., an]`` for ``A(q^-1) = 1 + a1 q^-1 + ... + an q^-n``,
- ``b = [b0, ..., b_{nb-1}]`` for ``B(q^-1) = b0 + b1 q^-1 + ...``, with an explicit input ``delay``
  in samples (paper 000 uses ``delay = 1`` and ``nb = n``).

Everything here is a pure function of the coefficients: poles, zeros, DC gain, modes, one-step
residuals, free-run simulation and frequency response; and of the record: the explicit regressor
matrix (:func:`regressor_matrix`, used by the LS baselines and the LP check's discrete fit).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.signal
import scipy.stats

from sysid._jsonable import jsonable
from sysid._validation import integer, number
from sysid.correlation import residual_tests, welch_spectra
from sysid.modes import Mode, modes_from_poles

__all__ = [
    "ArxFit",
    "ArxModel",
    "FrequencyResponse",
    "fit_diagnostics",
    "regressor_matrix",
    "simulation_fit_percent",
]


@dataclass(frozen=True, eq=False)
class ArxModel:
    """A SISO ARX model ``A(q^-1) y(t) = B(q^-1) u(t - delay) + e(t)``.

    Parameters
    ----------
    order : int
        Model order ``n`` (the degree of ``A``).
    a : ndarray
        ``[1, a1, ..., an]``.
    b : ndarray
        ``[b0, ..., b_{nb-1}]`` (``nb = n`` in the order sweep).
    delay : int
        Input delay in samples (``>= 0``).
    loss : float
        Mean squared one-step prediction error of the fit (``nan`` if unknown).
    dt : float
        Sample time in seconds.
    """

    order: int
    a: np.ndarray
    b: np.ndarray
    delay: int
    loss: float = float("nan")
    dt: float = 1.0
    _cache: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        a = np.asarray(self.a, dtype=float).copy()
        b = np.atleast_1d(np.asarray(self.b, dtype=float)).copy()
        if a.ndim != 1 or a.size < 1 or a[0] != 1.0:
            raise ValueError("ArxModel.a must be a 1-D array starting with 1: [1, a1, ..., an]")
        if b.ndim != 1:
            raise ValueError("ArxModel.b must be a 1-D array [b0, ..., b_{nb-1}]")
        delay = integer("ArxModel.delay", self.delay, minimum=0)
        number("ArxModel.dt", self.dt, minimum=0, open_low=True)
        a.flags.writeable = False
        b.flags.writeable = False
        object.__setattr__(self, "a", a)
        object.__setattr__(self, "b", b)
        object.__setattr__(self, "order", int(self.order))
        object.__setattr__(self, "delay", delay)
        object.__setattr__(self, "loss", float(self.loss))
        object.__setattr__(self, "dt", float(self.dt))

    # ----------------------------------------------------------------------------------------------
    # derived quantities
    @property
    def na(self) -> int:
        """Number of ``a`` coefficients after the leading 1."""
        return self.a.size - 1

    @property
    def nb(self) -> int:
        """Number of ``b`` coefficients."""
        return self.b.size

    @property
    def b_delayed(self) -> np.ndarray:
        """Numerator in powers of ``q^-1`` including the delay: ``[0]*delay + b``."""
        return np.concatenate([np.zeros(self.delay), self.b])

    @property
    def initial_samples(self) -> int:
        """First sample index at which the one-step prediction uses measured data only."""
        return max(self.na, self.delay + self.nb - 1, 0)

    @property
    def poles(self) -> np.ndarray:
        """Roots of ``z^n A(z^-1)`` (z-plane)."""
        if "poles" not in self._cache:
            self._cache["poles"] = np.roots(self.a) if self.na > 0 else np.zeros(0, complex)
        return self._cache["poles"].astype(complex)

    @property
    def zeros(self) -> np.ndarray:
        """Finite nonzero-degree roots of ``B`` (the delay's zeros at the origin are not listed)."""
        if "zeros" not in self._cache:
            bt = np.trim_zeros(self.b, "f")
            self._cache["zeros"] = np.roots(bt) if bt.size > 1 else np.zeros(0, complex)
        return self._cache["zeros"].astype(complex)

    @property
    def dc_gain(self) -> float:
        """Steady-state gain ``B(1) / A(1)`` (``inf`` if ``A(1) == 0``)."""
        den = float(np.sum(self.a))
        num = float(np.sum(self.b))
        if den == 0.0:
            return float("inf") if num != 0.0 else float("nan")
        return num / den

    @property
    def modes(self) -> list[Mode]:
        """Frequency (Hz) and damping ratio of each complex pole pair (``sysid.modes``)."""
        return modes_from_poles(self.poles, self.dt)

    @property
    def is_stable(self) -> bool:
        """True when every pole lies strictly inside the unit circle."""
        p = self.poles
        return bool(p.size == 0 or np.max(np.abs(p)) < 1.0)

    # ----------------------------------------------------------------------------------------------
    # time and frequency domain
    def one_step_residuals(self, u: np.ndarray, y: np.ndarray) -> np.ndarray:
        """One-step prediction errors ``e(t) = A(q^-1) y(t) - B(q^-1) u(t - delay)``.

        Parameters
        ----------
        u, y : array_like
            Input and output records of equal length ``N``.

        Returns
        -------
        ndarray
            ``e(t)`` for ``t = initial_samples, ..., N - 1`` (where every regressor is measured data);
            its length is ``N - initial_samples``.
        """
        return self._equation_error(u, y)[self.initial_samples :]

    def _equation_error(self, u: np.ndarray, y: np.ndarray) -> np.ndarray:
        """``A(q^-1) y(t) - B(q^-1) u(t - delay)`` over the whole record (samples before it taken as 0)."""
        u = np.asarray(u, dtype=float)
        y = np.asarray(y, dtype=float)
        if u.shape != y.shape or u.ndim != 1:
            raise ValueError("u and y must be 1-D arrays of the same length")
        return scipy.signal.lfilter(self.a, [1.0], y) - scipy.signal.lfilter(self.b_delayed, [1.0], u)

    def predict(self, u: np.ndarray, y: np.ndarray) -> np.ndarray:
        """One-step-ahead predicted output ``y(t) - e(t)`` for ``t >= initial_samples``.

        Parameters
        ----------
        u, y : array_like
            Input and output records of equal length.

        Returns
        -------
        ndarray
            Predictions, length ``N - initial_samples``.
        """
        y = np.asarray(y, dtype=float)
        return y[self.initial_samples :] - self.one_step_residuals(u, y)

    def simulate(self, u: np.ndarray, y0: np.ndarray | None = None) -> np.ndarray:
        """Free-run (simulated) output ``y_sim = q^-delay B / A u`` (``scipy.signal.lfilter``).

        Parameters
        ----------
        u : array_like
            Input record, length ``N``.
        y0 : array_like, optional
            Initial outputs ``y(0), ..., y(k-1)`` (``k <= N``; normally ``k = order``): they are copied into
            the result and act as the initial condition of the recursion from ``t = k`` on; earlier samples
            (``t < 0``) of input and output are taken as zero. Without ``y0`` the run starts from rest.

        Returns
        -------
        ndarray
            Simulated output, length ``N``.
        """
        u = np.asarray(u, dtype=float)
        bd = self.b_delayed
        if y0 is None or np.size(y0) == 0:
            return scipy.signal.lfilter(bd, self.a, u)
        y0 = np.atleast_1d(np.asarray(y0, dtype=float))
        k = y0.size
        if k > u.size:
            raise ValueError(f"y0 has {k} samples but u only {u.size}")
        out = np.empty(u.size)
        out[:k] = y0
        if k == u.size:
            return out
        # Past values as lfiltic wants them: most recent first.
        y_past = y0[::-1][: self.na]
        u_past = u[:k][::-1][: max(bd.size - 1, 0)]
        zi = scipy.signal.lfiltic(bd, self.a, y_past, u_past)
        out[k:], _ = scipy.signal.lfilter(bd, self.a, u[k:], zi=zi)
        return out

    def frequency_response(self, freq_hz: np.ndarray) -> np.ndarray:
        """Model frequency response ``H(e^{jw}) = e^{-jw delay} B(e^{-jw}) / A(e^{-jw})``, ``w = 2 pi f dt``.

        Parameters
        ----------
        freq_hz : array_like
            Frequencies in Hz (``0 .. 1/(2 dt)`` is the Nyquist range).

        Returns
        -------
        ndarray of complex
            ``H`` at each frequency (``scipy.signal.freqz``).
        """
        f = np.atleast_1d(np.asarray(freq_hz, dtype=float))
        w = 2.0 * np.pi * f * self.dt
        _, h = scipy.signal.freqz(self.b_delayed, self.a, worN=w)
        return np.asarray(h, dtype=complex)

    # ----------------------------------------------------------------------------------------------
    def to_dict(self) -> dict:
        """JSON-ready summary: coefficients, delay, loss, dt (NaN -> None)."""
        return jsonable(
            {
                "order": self.order,
                "a": self.a,
                "b": self.b,
                "delay": self.delay,
                "loss": self.loss,
                "dt": self.dt,
            }
        )


# ==================================================================================================
# A fitted model with its validation: the selected model of the order sweep (and of FMLS)
@dataclass(frozen=True, eq=False)
class FrequencyResponse:
    """Model and empirical frequency responses on one grid up to Nyquist.

    Parameters
    ----------
    frequency_hz : ndarray
        Grid ``0 .. 1/(2 dt)`` in Hz (the Welch segment's FFT bins).
    model : ndarray of complex
        ``H(e^{j 2 pi f dt})`` of the identified model.
    empirical : ndarray of complex
        Welch H1 estimate ``P_uy / P_uu`` from the data (Hann window, 50 % overlap).
    coherence : ndarray
        Magnitude-squared coherence ``|P_uy|^2 / (P_uu P_yy)`` (how far ``empirical`` can be trusted).
    nperseg : int
        Welch segment length in samples.
    """

    frequency_hz: np.ndarray
    model: np.ndarray
    empirical: np.ndarray
    coherence: np.ndarray
    nperseg: int

    def to_dict(self) -> dict:
        """Scalars only (the arrays are served as a curve): grid size, segment length, peaks."""
        f = self.frequency_hz
        mm = np.abs(self.model)
        me = np.abs(self.empirical)
        return jsonable(
            {
                "n_points": int(f.size),
                "max_frequency_hz": float(f[-1]) if f.size else None,
                "nperseg": int(self.nperseg),
                "empirical_method": "welch_h1",
                "model_peak_frequency_hz": float(f[np.argmax(mm)]) if f.size else None,
                "empirical_peak_frequency_hz": (
                    float(f[np.nanargmax(me)]) if np.any(np.isfinite(me)) else None
                ),
                "mean_coherence": float(np.nanmean(self.coherence)) if f.size else None,
            }
        )


@dataclass(frozen=True, eq=False, kw_only=True)
class ArxFit(ArxModel):
    """An ``ArxModel`` with its standard errors, validation tests and the arrays behind its curves.

    Built by :func:`fit_diagnostics`. Beyond the ``ArxModel`` fields and properties (``poles``, ``zeros``,
    ``dc_gain``, ``modes``):

    Parameters
    ----------
    std_errors : dict
        ``{"a": [se(a1)..se(an)], "b": [se(b0)..]}`` (``sigma^2 (Phi^T Phi)^-1``; ``a0 = 1`` has none).
    fit_percent : float
        ``100 (1 - ||y - y_sim|| / ||y - mean(y)||)`` of the free-run simulation.
    time : ndarray
        Sample times in s (``t0 + k dt``), length N.
    measured_output : ndarray
        ``y`` as fitted (after detrending), length N.
    simulated_output : ndarray
        Free-run simulation started from the first ``order`` measured outputs, length N.
    residual_time, residuals : ndarray
        One-step prediction errors and their times, from sample ``initial_samples`` on.
    residual_acf, acf_lags : ndarray
        Normalised residual autocorrelation at lags ``0..L``.
    acf_confidence : float
        The ``+-`` bound ``z_{1-alpha/2} / sqrt(n)`` for a white residual (2.58 / sqrt(n) at 99 %).
    whiteness : dict
        Ljung-Box test: ``statistic``, ``p_value``, ``lags``, ``df``, ``alpha``, ``passed``.
    cross_correlation : dict
        Residual / input test: ``statistic``, ``p_value``, ``lags``, ``df``, ``alpha``, ``passed``,
        ``max_abs_correlation``.
    residual_input_ccf, ccf_lags : ndarray
        Normalised residual / past-input cross-correlation at lags ``0..L``.
    frequency_response : FrequencyResponse
        Model and empirical (Welch H1) responses on one grid.
    """

    std_errors: dict
    fit_percent: float
    time: np.ndarray
    measured_output: np.ndarray
    simulated_output: np.ndarray
    residual_time: np.ndarray
    residuals: np.ndarray
    residual_acf: np.ndarray
    acf_lags: np.ndarray
    acf_confidence: float
    whiteness: dict
    cross_correlation: dict
    residual_input_ccf: np.ndarray
    ccf_lags: np.ndarray
    frequency_response: FrequencyResponse

    @property
    def arx_model(self) -> ArxModel:
        """The plain model (coefficients only)."""
        return ArxModel(self.order, self.a, self.b, self.delay, self.loss, self.dt)

    def to_dict(self) -> dict:
        """JSON-ready summary: coefficients, std errors, poles, modes, fit and tests (no N-length arrays)."""
        d = ArxModel.to_dict(self)
        d.update(
            jsonable(
                {
                    "std_errors": self.std_errors,
                    "poles": list(self.poles),
                    "zeros": list(self.zeros),
                    "dc_gain": self.dc_gain,
                    "stable": self.is_stable,
                    "modes": self.modes,
                    "fit_percent": self.fit_percent,
                    "n_residuals": int(self.residuals.size),
                    "residual_std": float(np.std(self.residuals)) if self.residuals.size else None,
                    "residual_acf": self.residual_acf,
                    "acf_lags": self.acf_lags,
                    "acf_confidence": self.acf_confidence,
                    "whiteness": self.whiteness,
                    "cross_correlation": self.cross_correlation,
                    "residual_input_ccf": self.residual_input_ccf,
                    "frequency_response": self.frequency_response,
                }
            )
        )
        return d

    def curves(self) -> dict:
        """The model's curves in the service's shape (``name``, ``x_label``, ``x``, ``series``, ``units``).

        Returns
        -------
        dict
            ``simulation``, ``residuals``, ``residual_acf``, ``residual_input_ccf``, ``frequency_response``.
        """
        fr = self.frequency_response
        n = self.acf_lags.size
        band = np.full(n, self.acf_confidence)
        cband = band[: self.ccf_lags.size]
        with np.errstate(divide="ignore"):
            mag_m = 20 * np.log10(np.abs(fr.model))
            mag_e = 20 * np.log10(np.abs(fr.empirical))
        return {
            "simulation": {"name": "simulation", "x_label": "time", "x": self.time,
                           "series": {"measured": self.measured_output, "simulated": self.simulated_output},
                           "units": {"time": "s"}},
            "residuals": {"name": "residuals", "x_label": "time", "x": self.residual_time,
                          "series": {"residual": self.residuals}, "units": {"time": "s"}},
            "residual_acf": {"name": "residual_acf", "x_label": "lag", "x": self.acf_lags,
                             "series": {"acf": self.residual_acf, "upper": band, "lower": -band},
                             "units": {"lag": "samples"}},
            "residual_input_ccf": {"name": "residual_input_ccf", "x_label": "lag", "x": self.ccf_lags,
                                   "series": {"ccf": self.residual_input_ccf, "upper": cband,
                                              "lower": -cband},
                                   "units": {"lag": "samples"}},
            "frequency_response": {
                "name": "frequency_response", "x_label": "frequency_hz", "x": fr.frequency_hz,
                "series": {"model_magnitude_db": mag_m, "empirical_magnitude_db": mag_e,
                           "model_phase_deg": np.degrees(np.unwrap(np.angle(fr.model))),
                           "empirical_phase_deg": np.degrees(np.angle(fr.empirical)),
                           "coherence": fr.coherence},
                "units": {"frequency_hz": "Hz", "model_magnitude_db": "dB", "empirical_magnitude_db": "dB",
                          "model_phase_deg": "deg", "empirical_phase_deg": "deg"}},
        }


def regressor_matrix(u: np.ndarray, y: np.ndarray, na: int, nb: int, delay: int, t0: int) -> np.ndarray:
    """ARX regressor rows ``[-y(t-1) .. -y(t-na), u(t-d) .. u(t-d-nb+1)]`` for ``t = t0 .. N-1``.

    Parameters
    ----------
    u, y : ndarray
        Records of length ``N``.
    na, nb : int
        Number of output and input lags.
    delay : int
        Input delay ``d``.
    t0 : int
        First row's time index (``>= max(na, delay + nb - 1)``).

    Returns
    -------
    ndarray
        ``(N - t0) x (na + nb)`` matrix.
    """
    N = y.size
    cols = [-y[t0 - i : N - i] for i in range(1, na + 1)]
    cols += [u[t0 - delay - j : N - delay - j] for j in range(nb)]
    return np.column_stack(cols)


def simulation_fit_percent(y: np.ndarray, y_sim: np.ndarray) -> float:
    """Normalised fit of a simulated output, ``100 (1 - ||y - y_sim|| / ||y - mean(y)||)`` in %.

    Parameters
    ----------
    y : ndarray
        Measured output.
    y_sim : ndarray
        Simulated output, same length.

    Returns
    -------
    float
        100 for a perfect simulation, 0 for one no better than the mean, ``nan`` for a constant ``y``.
    """
    den = np.linalg.norm(y - y.mean())
    return float(100.0 * (1.0 - np.linalg.norm(y - y_sim) / den)) if den > 0 else float("nan")


def _welch_segment(n: int) -> int:
    """Welch segment length: a power of two, about N/8, between 16 and 2048 (never above N)."""
    if n < 16:
        return n
    seg = 1 << int(np.floor(np.log2(max(n / 8.0, 16.0))))
    return int(min(2048, seg, n))


def fit_diagnostics(
    model: ArxModel,
    u: np.ndarray,
    y: np.ndarray,
    *,
    std_errors: dict | None = None,
    lags: int = 25,
    alpha: float = 0.01,
    t0: float = 0.0,
    nperseg: int | None = None,
) -> ArxFit:
    """Validate an ARX model on a record: residual tests, simulation fit, model vs empirical response.

    Parameters
    ----------
    model : ArxModel
        The model (``dt`` sets the time and frequency axes).
    u, y : array_like
        Input and output as fitted (already detrended), equal length ``N``.
    std_errors : dict, optional
        ``{"a": ..., "b": ...}`` from the estimator (NaN arrays if not given).
    lags : int
        Lags of the residual autocorrelation / Ljung-Box test and of the residual/input test.
    alpha : float
        Significance level of both tests and of ``acf_confidence``.
    t0 : float
        Time of the first sample in s.
    nperseg : int, optional
        Welch segment length (default: a power of two near N/8, at most 2048).

    Returns
    -------
    ArxFit
    """
    u = np.asarray(u, dtype=float)
    y = np.asarray(y, dtype=float)
    n_samples = y.size
    dt = model.dt
    k0 = model.initial_samples
    e = model.one_step_residuals(u, y)
    n_e = e.size
    L = int(max(1, min(lags, n_e - 2)))
    # whiteness, and residual e(t) against input u(t - tau), tau = 0..L (u aligned with e)
    tests = residual_tests(e, u[k0:], L, alpha=alpha)
    acf, white, cc, ccf = tests["acf"], tests["whiteness"], tests["cross_correlation"], tests["ccf"]
    with np.errstate(over="ignore", invalid="ignore"):
        y_sim = model.simulate(u, y[: model.na])
        fit = simulation_fit_percent(y, y_sim)
    if not np.isfinite(fit):
        fit = float("-inf")
    seg = nperseg or _welch_segment(n_samples)
    f, Puu, Pyy, Puy = welch_spectra(u, y, seg, dt)
    with np.errstate(divide="ignore", invalid="ignore"):
        h1 = np.where(Puu > 0, Puy / Puu, np.nan + 0j)
        coh = np.where((Puu > 0) & (Pyy > 0), np.abs(Puy) ** 2 / (Puu * Pyy), np.nan)
    fr = FrequencyResponse(frequency_hz=f, model=model.frequency_response(f), empirical=h1, coherence=coh,
                           nperseg=seg)
    if std_errors is None:
        std_errors = {"a": np.full(model.na, np.nan), "b": np.full(model.nb, np.nan)}
    time = t0 + dt * np.arange(n_samples)
    z = float(scipy.stats.norm.ppf(1.0 - alpha / 2.0))
    return ArxFit(
        order=model.order, a=model.a, b=model.b, delay=model.delay, loss=model.loss, dt=dt,
        std_errors={k: np.asarray(v, dtype=float) for k, v in std_errors.items()},
        fit_percent=float(fit),
        time=time,
        measured_output=y,
        simulated_output=y_sim,
        residual_time=time[k0:],
        residuals=e,
        residual_acf=acf,
        acf_lags=np.arange(L + 1),
        acf_confidence=z / np.sqrt(max(n_e, 1)),
        whiteness=white,
        cross_correlation=cc,
        residual_input_ccf=ccf,
        ccf_lags=np.arange(L + 1),
        frequency_response=fr,
    )
