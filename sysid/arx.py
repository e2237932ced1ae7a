"""The ARX model shape shared by the order sweep and FMLS: one output, one or several inputs (MISO).

``A(q^-1) y(t) = sum_i B_i(q^-1) u_i(t - nk_i) + e(t)`` with (DESIGN.md conventions)

- ``a = [1, a1, ..., an]`` for ``A(q^-1) = 1 + a1 q^-1 + ... + an q^-n``,
- ``b = [b0, ..., b_{nb-1}]`` for ``B(q^-1) = b0 + b1 q^-1 + ...`` of a single input, or an
  ``(n_inputs, nb)`` array (row ``i`` is ``B_i``; a shorter ``B_i`` ends in zeros), with an explicit input
  ``delay`` in samples (``nk``: an int, or one per input; paper 000 uses ``delay = 1`` and ``nb = n``),
- operating point ``u_offset`` (one per input) and ``y_offset``: the model relates the deviations
  ``u - u_offset`` and ``y - y_offset`` (what ``detrend="mean"`` removed), and every method that takes a
  record (:meth:`ArxModel.simulate`, :meth:`ArxModel.predict`, :meth:`ArxModel.one_step_residuals`) takes
  it in record units and puts the offsets back.

Everything here is a pure function of the coefficients: poles, zeros, DC gain, modes, one-step residuals,
k-step prediction, free-run simulation, step/impulse and frequency response, export (``to_dict`` /
``from_dict``, ``to_scipy``, ``to_ss``); and of the record: the explicit regressor matrix
(:func:`regressor_matrix`, used by the LS baselines and the LP check's discrete fit).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np
import scipy.signal
import scipy.special

try:  # the C filter behind scipy.signal.lfilter (see _lfilter)
    from scipy.signal._sigtools import _linear_filter
except ImportError:  # pragma: no cover - a scipy that moved it: lfilter itself (the same numbers)
    _linear_filter = None

from sysid._jsonable import jsonable, real_array
from sysid._validation import integer, number
from sysid.correlation import residual_tests_inputs, welch_spectra
from sysid.modes import Mode, modes_from_poles

__all__ = [
    "ArxFit",
    "ArxModel",
    "FrequencyResponse",
    "fit_diagnostics",
    "regressor_matrix",
    "rms_scale",
    "scaled_fit",
    "simulation_fit_percent",
]


@dataclass(frozen=True, eq=False)
class ArxModel:
    """An ARX model ``A(q^-1) y(t) = sum_i B_i(q^-1) u_i(t - nk_i) + e(t)`` around an operating point.

    Parameters
    ----------
    order : int
        Model order ``n`` (the degree of ``A``).
    a : array_like
        ``[1, a1, ..., an]``.
    b : array_like
        ``[b0, ..., b_{nb-1}]`` (one input; ``nb = n`` in the order sweep) or ``(n_inputs, nb)``.
    delay : int or sequence of int
        Input delay ``nk`` in samples (``>= 0``), one for all inputs or one per input.
    loss : float
        Mean squared one-step prediction error of the fit (``nan`` if unknown).
    dt : float
        Sample time in seconds.
    u_offset : float or sequence of float
        Input operating point (one per input), subtracted from ``u`` before the model sees it.
    y_offset : float
        Output operating point, added to what the model produces.
    """

    order: int
    a: np.ndarray
    b: np.ndarray
    delay: int | tuple
    loss: float = float("nan")
    dt: float = 1.0
    u_offset: float | np.ndarray = 0.0
    y_offset: float = 0.0
    _cache: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        a = np.asarray(self.a, dtype=float).copy()
        b = np.atleast_1d(np.asarray(self.b, dtype=float)).copy()
        if a.ndim != 1 or a.size < 1 or a[0] != 1.0:
            raise ValueError("ArxModel.a must be a 1-D array starting with 1: [1, a1, ..., an]")
        if b.ndim not in (1, 2) or (b.ndim == 2 and b.shape[0] < 1):
            raise ValueError("ArxModel.b must be [b0, ..., b_{nb-1}] or an (n_inputs, nb) array")
        n_in = 1 if b.ndim == 1 else b.shape[0]
        if np.ndim(self.delay) == 0:
            delay = integer("ArxModel.delay", self.delay, minimum=0)
        else:
            delays = [integer("ArxModel.delay", d, minimum=0) for d in np.asarray(self.delay).ravel()]
            if len(delays) != n_in:
                raise ValueError(f"ArxModel.delay has {len(delays)} entries for {n_in} input(s)")
            delay = delays[0] if b.ndim == 1 else tuple(delays)
        u_off = np.asarray(self.u_offset, dtype=float)
        if b.ndim == 1:
            if u_off.size != 1:
                raise ValueError("ArxModel.u_offset must be one number for a single-input model")
            u_off = float(u_off.ravel()[0])
        else:
            u_off = np.broadcast_to(u_off.ravel() if u_off.size > 1 else u_off.reshape(()), (n_in,)).copy()
            u_off.flags.writeable = False
        number("ArxModel.dt", self.dt, minimum=0, open_low=True)
        a.flags.writeable = False
        b.flags.writeable = False
        object.__setattr__(self, "a", a)
        object.__setattr__(self, "b", b)
        object.__setattr__(self, "order", int(self.order))
        object.__setattr__(self, "delay", delay)
        object.__setattr__(self, "loss", float(self.loss))
        object.__setattr__(self, "dt", float(self.dt))
        object.__setattr__(self, "u_offset", u_off)
        object.__setattr__(self, "y_offset", float(self.y_offset))

    @classmethod
    def _checked(cls, order: int, a: np.ndarray, b: np.ndarray, delay: int, loss: float, dt: float,
                 u_offset: float, y_offset: float) -> ArxModel:
        """A single-input ``ArxModel`` from arguments already in the form ``__post_init__`` gives them
        (fresh 1-D float arrays, ``a[0] == 1``, an int ``delay >= 0``, ``dt > 0``), without checking them
        again: the order sweep builds one model per order."""
        self = object.__new__(cls)
        a.flags.writeable = False
        b.flags.writeable = False
        fields = (("order", int(order)), ("a", a), ("b", b), ("delay", delay), ("loss", float(loss)),
                  ("dt", float(dt)), ("u_offset", u_offset), ("y_offset", float(y_offset)), ("_cache", {}))
        for name, value in fields:
            object.__setattr__(self, name, value)
        return self

    # ----------------------------------------------------------------------------------------------
    # structure
    @property
    def n_inputs(self) -> int:
        """Number of inputs (rows of a 2-D ``b``)."""
        return 1 if self.b.ndim == 1 else int(self.b.shape[0])

    @property
    def na(self) -> int:
        """Number of ``a`` coefficients after the leading 1."""
        return self.a.size - 1

    @property
    def nb(self) -> int:
        """Number of ``b`` coefficients (per input)."""
        return int(self.b.shape[-1])

    @property
    def delays(self) -> tuple[int, ...]:
        """Input delay ``nk`` of each input."""
        d = self.delay
        return tuple(d) if isinstance(d, tuple) else (int(d),) * self.n_inputs

    @property
    def b_rows(self) -> np.ndarray:
        """``b`` as an ``(n_inputs, nb)`` array (a single-input ``b`` as one row)."""
        return self.b.reshape(self.n_inputs, -1)

    @property
    def b_delayed(self) -> np.ndarray:
        """Numerator in powers of ``q^-1`` including the delay: ``[0]*delay + b`` (one row per input for
        several inputs, padded with trailing zeros to one length)."""
        if "b_delayed" not in self._cache:  # formed once (a job reads it ~6 times), handed out as a copy
            rows = [np.concatenate([np.zeros(d), r]) for d, r in zip(self.delays, self.b_rows, strict=True)]
            if self.b.ndim == 1:
                out = rows[0]
            else:
                out = np.zeros((len(rows), max(r.size for r in rows)))
                for i, r in enumerate(rows):
                    out[i, : r.size] = r
            self._cache["b_delayed"] = out
        return self._cache["b_delayed"].copy()

    @property
    def initial_samples(self) -> int:
        """First sample index at which the one-step prediction uses measured data only."""
        return max(self.na, max(d + self.nb - 1 for d in self.delays), 0)

    @property
    def poles(self) -> np.ndarray:
        """Roots of ``z^n A(z^-1)`` (z-plane)."""
        if "poles" not in self._cache:
            self._cache["poles"] = np.roots(self.a) if self.na > 0 else np.zeros(0, complex)
        return self._cache["poles"].astype(complex)

    @property
    def zeros(self) -> np.ndarray | list[np.ndarray]:
        """Finite nonzero-degree roots of ``B`` (the delay's zeros at the origin are not listed); a list of
        one array per input for several inputs."""
        if "zeros" not in self._cache:
            out = []
            for r in self.b_rows:
                nz = np.flatnonzero(r)  # np.trim_zeros of both ends, without its argument handling
                bt = r[nz[0] : nz[-1] + 1] if nz.size else r[:0]
                out.append(np.roots(bt) if bt.size > 1 else np.zeros(0, complex))
            self._cache["zeros"] = out
        z = [x.astype(complex) for x in self._cache["zeros"]]
        return z[0] if self.b.ndim == 1 else z

    @property
    def dc_gain(self) -> float | np.ndarray:
        """Steady-state gain ``B_i(1) / A(1)`` (``inf`` if ``A(1) == 0``); one per input for several."""
        den = float(np.sum(self.a))
        num = np.sum(self.b_rows, axis=1)
        g = num / den if den != 0.0 else np.where(num != 0, np.inf, np.nan)
        return float(g[0]) if self.b.ndim == 1 else g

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
    # records in, deviations out
    def _inputs(self, u: np.ndarray) -> np.ndarray:
        """``u - u_offset`` as an ``(n_inputs, N)`` array (``u`` is ``(N,)`` or ``(N, n_inputs)``)."""
        u = np.asarray(u, dtype=float)
        if u.ndim == 1 and self.n_inputs == 1:
            u = u[None, :]
        elif u.ndim == 2 and u.shape[1] == self.n_inputs:
            u = u.T
        else:
            raise ValueError(f"u must have shape (N,) or (N, {self.n_inputs}) for a model of "
                             f"{self.n_inputs} input(s); got {u.shape}")
        off = self.u_offset  # a float for one input (np.any's dispatch costs more than the test)
        return u - np.reshape(off, (-1, 1)) if (bool(off) if isinstance(off, float) else np.any(off)) else u

    def _forced(self, du: np.ndarray) -> np.ndarray:
        """``sum_i q^-nk_i B_i(q^-1) du_i(t)`` (past inputs taken as zero deviation)."""
        bd = np.atleast_2d(self.b_delayed)
        return sum(_fir(bd[i], du[i]) for i in range(du.shape[0]))

    def _equation_error(self, u: np.ndarray, y: np.ndarray) -> np.ndarray:
        """``A(q^-1) dy(t) - sum_i B_i(q^-1) du_i(t - nk_i)`` over the whole record (earlier samples 0)."""
        du = self._inputs(u)
        y = np.asarray(y, dtype=float)
        if y.ndim != 1 or y.size != du.shape[1]:
            raise ValueError(f"y must be a 1-D array as long as u ({du.shape[1]}); got shape {y.shape}")
        return _fir(self.a, y - self.y_offset if self.y_offset else y) - self._forced(du)

    def one_step_residuals(self, u: np.ndarray, y: np.ndarray) -> np.ndarray:
        """One-step prediction errors ``e(t) = A(q^-1) y(t) - sum_i B_i(q^-1) u_i(t - nk_i)``.

        Parameters
        ----------
        u : array_like, shape (N,) or (N, n_inputs)
            Input record (record units; ``u_offset`` is removed).
        y : array_like, shape (N,)
            Output record.

        Returns
        -------
        ndarray
            ``e(t)`` for ``t = initial_samples, ..., N - 1`` (where every regressor is measured data);
            its length is ``N - initial_samples``.
        """
        return self._equation_error(u, y)[self.initial_samples :]

    def predict(self, u: np.ndarray, y: np.ndarray, k: int = 1) -> np.ndarray:
        """``k``-step-ahead predicted output ``y_hat(t | t - k)`` (MATLAB's ``predict``).

        The prediction of ``y(t)`` uses measured outputs up to ``t - k`` and inputs up to ``t``; later
        outputs are replaced by their own predictions (``k = 1``: ``y(t) - e(t)``). Samples before the
        record count as the operating point.

        Parameters
        ----------
        u : array_like, shape (N,) or (N, n_inputs)
            Input record.
        y : array_like, shape (N,)
            Measured output.
        k : int
            Prediction horizon ``>= 1``.

        Returns
        -------
        ndarray
            Predictions, length ``N`` (the first ``initial_samples + k - 1`` start from the operating point).
        """
        k = integer("k", k, minimum=1)
        du = self._inputs(u)
        dy = np.asarray(y, dtype=float) - self.y_offset
        if dy.ndim != 1 or dy.size != du.shape[1]:
            raise ValueError(f"y must be a 1-D array as long as u ({du.shape[1]}); got shape {dy.shape}")
        forced = self._forced(du)
        a = self.a[1:]

        def shifted(x: np.ndarray, i: int) -> np.ndarray:
            return np.concatenate([np.zeros(i), x[: x.size - i]]) if i else x

        # P[j][t] = prediction of y(t) from outputs up to t - j: P_j = forced - sum_i a_i z_{j,i}(t - i),
        # z_{j,i} = P_{j-i} if i < j else the measured y
        preds: list[np.ndarray] = []
        for j in range(1, k + 1):
            p = forced.copy()
            for i, ai in enumerate(a, start=1):
                if ai != 0.0:
                    p -= ai * shifted(preds[j - i - 1] if i < j else dy, i)
            preds.append(p)
        return preds[-1] + self.y_offset

    def simulate(self, u: np.ndarray, y0: np.ndarray | None = None) -> np.ndarray:
        """Free-run (simulated) output ``y_sim = y_offset + sum_i q^-nk_i B_i / A (u_i - u_offset_i)``.

        Parameters
        ----------
        u : array_like, shape (N,) or (N, n_inputs)
            Input record (record units).
        y0 : array_like, optional
            Initial outputs ``y(0), ..., y(k-1)`` (record units, ``k <= N``; normally ``k = order``): they
            are copied into the result and act as the initial condition of the recursion from ``t = k`` on;
            earlier samples (``t < 0``) are taken at the operating point. Without ``y0`` the run starts
            from rest at the operating point.

        Returns
        -------
        ndarray
            Simulated output, length ``N``.
        """
        du = self._inputs(u)
        bd = np.atleast_2d(self.b_delayed)
        N = du.shape[1]
        if y0 is None or np.size(y0) == 0:
            return sum(_lfilter(bd[i], self.a, du[i]) for i in range(du.shape[0])) + self.y_offset
        dy0 = np.atleast_1d(np.asarray(y0, dtype=float)) - self.y_offset
        k = dy0.size
        if k > N:
            raise ValueError(f"y0 has {k} samples but u only {N}")
        out = np.empty(N)
        out[:k] = dy0
        if k < N:
            # y(t) for t >= k: the ARX recursion with the measured y0 as past outputs. With
            # w = A dy - B du the recursion is A dy = B du for t >= k, i.e. dy = (B du + w_init) / A with
            # the initial condition carried by lfiltic (past values most recent first).
            y_past = dy0[::-1][: self.na]
            sims = np.zeros(N - k)
            for i in range(du.shape[0]):
                u_past = du[i, :k][::-1][: max(bd.shape[1] - 1, 0)]
                zi = _initial_state(bd[i], self.a, y_past if i == 0 else np.zeros(0), u_past)
                sims += _lfilter(bd[i], self.a, du[i, k:], zi)[0]
            out[k:] = sims
        return out + self.y_offset

    def step_response(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        """Response to a unit step of each input from rest (deviations, no offsets), ``n`` samples.

        Parameters
        ----------
        n : int
            Number of samples.

        Returns
        -------
        t, y : ndarray
            Times ``k dt`` and the response, shape ``(n,)`` (one input) or ``(n, n_inputs)``.
        """
        return self._unit_response(n, np.ones(integer("n", n, minimum=1)))

    def impulse_response(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        """Response to a unit pulse ``u(0) = 1`` of each input from rest, ``n`` samples (the Markov
        parameters ``h(0), h(1), ...``).

        Parameters
        ----------
        n : int
            Number of samples.

        Returns
        -------
        t, y : ndarray
            Times ``k dt`` and the response, shape ``(n,)`` or ``(n, n_inputs)``.
        """
        u = np.zeros(integer("n", n, minimum=1))
        u[0] = 1.0
        return self._unit_response(n, u)

    def _unit_response(self, n: int, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        bd = np.atleast_2d(self.b_delayed)
        with np.errstate(over="ignore", invalid="ignore"):
            ys = np.column_stack([_lfilter(r, self.a, u) for r in bd])
        return self.dt * np.arange(n), ys[:, 0] if self.b.ndim == 1 else ys

    def frequency_response(self, freq_hz: np.ndarray) -> np.ndarray:
        """Frequency response ``H_i(e^{jw}) = e^{-jw nk_i} B_i(e^{-jw}) / A(e^{-jw})``, ``w = 2 pi f dt``.

        Parameters
        ----------
        freq_hz : array_like
            Frequencies in Hz (``0 .. 1/(2 dt)`` is the Nyquist range).

        Returns
        -------
        ndarray of complex
            ``H`` at each frequency (``scipy.signal.freqz``), shape ``(F,)`` or ``(F, n_inputs)``.
        """
        f = np.atleast_1d(np.asarray(freq_hz, dtype=float))
        w = 2.0 * np.pi * f * self.dt
        if self.b.ndim == 1:
            return _freqz(self.b_delayed, self.a, w)
        return np.column_stack([_freqz(r, self.a, w) for r in self.b_delayed])

    # ----------------------------------------------------------------------------------------------
    # export
    def to_scipy(self) -> scipy.signal.dlti | list[scipy.signal.dlti]:
        """The model as ``scipy.signal.dlti`` transfer function(s) in ``z`` (of the deviations).

        Returns
        -------
        scipy.signal.dlti or list of them
            ``z^-nk B(z^-1) / A(z^-1)`` written in positive powers of ``z``; one per input for several.
        """
        out = []
        for r in np.atleast_2d(self.b_delayed):
            L = max(r.size, self.a.size)
            num = np.trim_zeros(np.concatenate([r, np.zeros(L - r.size)]), "f")  # z^-nk: lower degree
            num = num if num.size else np.zeros(1)
            den = np.concatenate([self.a, np.zeros(L - self.a.size)])
            out.append(scipy.signal.dlti(num, den, dt=self.dt))
        return out[0] if self.b.ndim == 1 else out

    def to_ss(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """A discrete state-space form ``x(t+1) = A x(t) + B du(t)``, ``dy(t) = C x(t) + D du(t)``.

        Observer canonical form of the common denominator, so several inputs share one state of dimension
        ``max(n, nk_i + nb - 1)``; with ``x(0) = 0`` it reproduces :meth:`simulate` from rest
        (``scipy.signal.dlsim`` on ``u - u_offset``, plus ``y_offset``).

        Returns
        -------
        A, B, C, D : ndarray
            Shapes ``(nx, nx)``, ``(nx, n_inputs)``, ``(1, nx)``, ``(1, n_inputs)``.
        """
        bd = np.atleast_2d(self.b_delayed)
        L = max(bd.shape[1], self.a.size)
        a = np.concatenate([self.a, np.zeros(L - self.a.size)])
        bp = np.zeros((bd.shape[0], L))
        bp[:, : bd.shape[1]] = bd
        nx = L - 1
        A = np.zeros((nx, nx))
        A[:, 0] = -a[1:]
        A[: nx - 1, 1:] = np.eye(nx - 1)
        B = (bp[:, 1:] - np.outer(bp[:, 0], a[1:])).T
        C = np.zeros((1, nx))
        if nx:
            C[0, 0] = 1.0
        D = bp[:, 0][None, :]
        return A, B, C, D

    def to_dict(self) -> dict:
        """JSON-ready model: coefficients, delay, offsets, loss, dt (NaN -> None) (:meth:`from_dict`)."""
        # each leaf converted once (the sweep's document holds one of these per order)
        return {
            "order": int(self.order),
            "a": real_array(self.a),  # float arrays (__post_init__): jsonable's branch for them
            "b": real_array(self.b),
            "delay": [int(d) for d in self.delay] if isinstance(self.delay, tuple) else int(self.delay),
            "loss": _finite_or_none(self.loss),
            "dt": _finite_or_none(self.dt),
            "n_inputs": self.n_inputs,
            "u_offset": jsonable(self.u_offset),
            "y_offset": _finite_or_none(self.y_offset),
        }

    @classmethod
    def from_dict(cls, d: dict) -> ArxModel:
        """The plain model back from :meth:`to_dict` (or from any document holding its keys).

        Parameters
        ----------
        d : dict
            ``order``, ``a``, ``b``, ``delay`` and optionally ``loss``, ``dt``, ``u_offset``, ``y_offset``.

        Returns
        -------
        ArxModel
        """
        loss = d.get("loss")
        return ArxModel(
            order=int(d["order"]),
            a=np.asarray(d["a"], dtype=float),
            b=np.asarray(d["b"], dtype=float),
            delay=tuple(d["delay"]) if isinstance(d["delay"], list) else int(d["delay"]),
            loss=float("nan") if loss is None else float(loss),
            dt=float(d.get("dt", 1.0)),
            u_offset=d.get("u_offset", 0.0),
            y_offset=float(d.get("y_offset", 0.0)),
        )


def _finite_or_none(x: float) -> float | None:
    """A float field as JSON (``jsonable`` of a float): ``None`` for NaN or an infinity."""
    return x if math.isfinite(x) else None


def _time_axis(t0: float, dt: float, n: int) -> np.ndarray:
    """``t0 + dt * np.arange(n)``, bit for bit (the integers are exact in float64, and ``x * dt`` and
    ``t0 + x`` are the same roundings in either order), in place in one array instead of three."""
    t = np.arange(n, dtype=np.float64)
    np.multiply(t, dt, out=t)
    np.add(t, t0, out=t)
    return t


def _std(x: np.ndarray) -> float:
    """``float(np.std(x))`` of a 1-D float array: numpy's own operations (the mean as the sum over ``n``, the
    squared deviations' sum over ``n``, its square root) without the function's dispatch."""
    n = x.size
    d = x - np.add.reduce(x, keepdims=True) / n
    np.square(d, out=d)
    return math.sqrt(np.add.reduce(d) / n)


def _horner(x: np.ndarray, c: np.ndarray) -> np.ndarray:
    """``sum_k c[k] x^k`` by Horner's rule from the highest coefficient (``scipy.signal``'s polyval)."""
    y = np.full(x.shape, c[-1], dtype=complex)
    for ck in c[-2::-1]:
        y = ck + y * x
    return y


def _freqz(b: np.ndarray, a: np.ndarray, w: np.ndarray) -> np.ndarray:
    """``scipy.signal.freqz(b, a, worN=w)[1]`` for real coefficients and an array of ``w`` (rad/sample):
    the same operations in the same order, without the function's argument handling (it ran twice per
    job)."""
    w = 2 * np.pi * w / (2 * np.pi)  # freqz's w = 2 pi w / fs with its default fs = 2 pi
    zm1 = np.exp(-1j * w)
    return _horner(zm1, b) / _horner(zm1, a)


def _unwrap(p: np.ndarray) -> np.ndarray:
    """``np.unwrap(p, axis=0)`` of a 2-D array (the same operations, without its argument handling)."""
    dd = np.diff(p, axis=0)
    ddmod = np.mod(dd + np.pi, 2 * np.pi) - np.pi
    ddmod[(ddmod == -np.pi) & (dd > 0)] = np.pi
    correct = ddmod - dd
    correct[np.abs(dd) < np.pi] = 0
    up = np.array(p, copy=True, dtype=float)
    up[1:] += np.cumsum(correct, axis=0)
    return up


def _initial_state(b: np.ndarray, a: np.ndarray, y_past: np.ndarray, u_past: np.ndarray) -> np.ndarray:
    """``scipy.signal.lfiltic(b, a, y_past, u_past)`` for float coefficients with ``a[0] == 1``: the same
    sums in the same order, without its array-API dispatch (past values most recent first)."""
    N, M = a.size - 1, b.size - 1
    x = u_past if u_past.size >= M else np.concatenate((u_past, np.zeros(M - u_past.size)))
    y = y_past if y_past.size >= N else np.concatenate((y_past, np.zeros(N - y_past.size)))
    zi = np.zeros(max(M, N))
    total = np.add.reduce  # what np.sum(..., axis=0) calls
    for m in range(M):
        zi[m] = total(b[m + 1 :] * x[: M - m], axis=0)
    for m in range(N):
        zi[m] -= total(a[m + 1 :] * y[: N - m], axis=0)
    return zi


def _lfilter(b: np.ndarray, a: np.ndarray, x: np.ndarray, zi: np.ndarray | None = None):  # noqa: ANN202
    """``scipy.signal.lfilter(b, a, x, zi=zi)`` of 1-D float arrays: for ``a`` of two or more coefficients the
    function's own call of its C filter on the same arrays, without its array-API dispatch and argument
    checks (~30 us of a ~110 us call on 10^4 samples; the step and impulse responses are a few us of work).

    Returns
    -------
    ndarray, or (ndarray, ndarray) with ``zi``
        The filtered ``x`` (and the final state), as ``lfilter`` gives them.
    """
    if a.size < 2 or _linear_filter is None:  # lfilter's FIR route (np.convolve), or a scipy that moved it
        return scipy.signal.lfilter(b, a, x) if zi is None else scipy.signal.lfilter(b, a, x, zi=zi)
    return _linear_filter(b, a, x, -1) if zi is None else _linear_filter(b, a, x, -1, zi)


def _fir(taps: np.ndarray, x: np.ndarray) -> np.ndarray:
    """``sum_k taps[k] x(t - k)`` with ``x(t < 0) = 0`` (``lfilter(taps, [1], x)``, by ``np.convolve``)."""
    return np.convolve(x, taps)[: x.size] if taps.size else np.zeros_like(x)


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
        mm = np.abs(self.model).reshape(f.size, -1)
        me = np.abs(self.empirical).reshape(f.size, -1)
        if me.shape[1] == 1:  # one input: the peaks of the column itself (NaN where it is NaN)
            mm, me = mm[:, 0], me[:, 0]
        else:
            mm = mm.max(axis=1)
            me = np.where(np.all(np.isnan(me), axis=1), np.nan,
                          np.nanmax(np.nan_to_num(me, nan=-1.0), axis=1))
        # np.nanmean's own operations (the sum of the array with its NaNs as 0, over their count)
        seen = ~np.isnan(self.coherence)
        n_seen = np.count_nonzero(seen)
        mean_coherence = np.sum(np.where(seen, self.coherence, 0.0)) / n_seen if n_seen else np.nan
        return jsonable(
            {
                "n_points": int(f.size),
                "max_frequency_hz": float(f[-1]) if f.size else None,
                "nperseg": int(self.nperseg),
                "empirical_method": "welch_h1",
                "model_peak_frequency_hz": float(f[np.argmax(mm)]) if f.size else None,
                "empirical_peak_frequency_hz": (  # np.nanargmax's operations: NaN as -inf, then argmax
                    float(f[np.argmax(np.where(np.isnan(me), -np.inf, me))]) if np.any(np.isfinite(me))
                    else None
                ),
                "mean_coherence": float(mean_coherence) if f.size else None,
            }
        )


@dataclass(frozen=True, eq=False)
class _Record:
    """The record an :class:`ArxFit` is judged on, in RMS units (no overflow at any record scale).

    ``us = (u - u_offset) / s_u`` per input (``(n_inputs, N)``), ``ys = (y - y_offset) / s_y``; ``model`` is
    the fit's model in those units (its own residual definition kept, e.g. FMLS's ``C (A y - B u)``).
    """

    model: ArxModel
    us: np.ndarray
    ys: np.ndarray
    s_u: np.ndarray
    s_y: float
    lags: int
    alpha: float
    t0: float
    nperseg: int


@dataclass(frozen=True, eq=False, kw_only=True)
class ArxFit(ArxModel):
    """An ``ArxModel`` with its standard errors, validation tests and the arrays behind its curves.

    Built by :func:`fit_diagnostics`. Beyond the ``ArxModel`` fields and properties (``poles``, ``zeros``,
    ``dc_gain``, ``modes``, and the methods ``simulate``, ``predict``, ``frequency_response``, ...) it has the
    fields ``std_errors`` and ``covariance`` and the diagnostics below, each computed on first use (and
    kept): a caller that does not look at the Welch estimate or the residual tests does not pay for them.

    Parameters
    ----------
    std_errors : dict
        ``{"a": [se(a1)..se(an)], "b": [se(b0)..]}`` (``sigma^2 (Phi^T Phi)^-1``; ``a0 = 1`` has none);
        ``b`` has the shape of the model's ``b``.
    covariance : ndarray or None
        Covariance of ``[a1..an, b (row by row)]`` (the band of :meth:`frequency_band`).
    record : _Record
        The record behind the diagnostics (see :func:`fit_diagnostics`).

    Attributes
    ----------
    fit_percent : float
        ``100 (1 - ||y - y_sim|| / ||y - mean(y)||)`` of the free-run simulation; ``nan`` when the
        simulation diverges (an unstable model), not a meaningless ``-1e115``.
    time : ndarray
        Sample times in s (``t0 + k dt``), length N.
    measured_output : ndarray
        ``y`` in record units (offsets included), length N.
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
        ``max_abs_correlation`` (several inputs: the input with the smallest p-value, ``input`` its index).
    residual_input_ccf, ccf_lags : ndarray
        Normalised residual / past-input cross-correlation at lags ``0..L`` (of that input).
    frequency_data : FrequencyResponse
        Model and empirical (Welch H1, per input) responses on one grid (the model's own response at any
        frequency is the method :meth:`frequency_response`).
    """

    std_errors: dict
    covariance: np.ndarray | None = None
    record: _Record = field(repr=False)

    def _cached(self, key: str, compute):  # noqa: ANN001, ANN202 - a small memo helper
        if key not in self._cache:
            self._cache[key] = compute()
        return self._cache[key]

    # -- the record ---------------------------------------------------------------------------------
    @property
    def time(self) -> np.ndarray:
        r = self.record
        return self._cached("time", lambda: _time_axis(r.t0, self.dt, r.ys.size))

    @property
    def measured_output(self) -> np.ndarray:
        r = self.record
        return self._cached("measured", lambda: r.ys * r.s_y + self.y_offset)

    # -- residuals and their tests -------------------------------------------------------------------
    @property
    def residuals(self) -> np.ndarray:
        r = self.record
        return self._cached("residuals", lambda: r.model.one_step_residuals(self._us_arg, r.ys) * r.s_y)

    @property
    def _us_arg(self) -> np.ndarray:
        us = self.record.us
        return us[0] if us.shape[0] == 1 else us.T

    @property
    def residual_time(self) -> np.ndarray:
        return self.time[self.time.size - self.residuals.size :]

    def _tests(self) -> dict:
        def compute() -> dict:
            r = self.record
            e = self.residuals / r.s_y
            k0 = r.ys.size - e.size
            L = int(max(1, min(r.lags, e.size - 2)))
            t = residual_tests_inputs(e, r.us[:, k0:], L, alpha=r.alpha)
            z = float(scipy.special.ndtri(1.0 - r.alpha / 2.0))  # scipy.stats.norm.ppf
            return {"acf": t["acf"], "whiteness": t["whiteness"], "cc": t["cross_correlation"],
                    "ccf": t["ccf"], "lags": np.arange(L + 1), "confidence": z / np.sqrt(max(e.size, 1))}

        return self._cached("tests", compute)

    @property
    def residual_acf(self) -> np.ndarray:
        return self._tests()["acf"]

    @property
    def acf_lags(self) -> np.ndarray:
        return self._tests()["lags"]

    @property
    def acf_confidence(self) -> float:
        return self._tests()["confidence"]

    @property
    def whiteness(self) -> dict:
        return self._tests()["whiteness"]

    @property
    def cross_correlation(self) -> dict:
        return self._tests()["cc"]

    @property
    def residual_input_ccf(self) -> np.ndarray:
        return self._tests()["ccf"]

    @property
    def ccf_lags(self) -> np.ndarray:
        return self._tests()["lags"]

    # -- simulation ----------------------------------------------------------------------------------
    @property
    def simulated_output(self) -> np.ndarray:
        r = self.record

        def compute() -> np.ndarray:
            with np.errstate(over="ignore", invalid="ignore"):
                return r.model.simulate(self._us_arg, r.ys[: r.model.na]) * r.s_y + self.y_offset

        return self._cached("simulated", compute)

    @property
    def fit_percent(self) -> float:
        r = self.record
        return self._cached("fit", lambda: simulation_fit_percent(
            r.ys, (self.simulated_output - self.y_offset) / r.s_y, diverged_as_nan=True))

    @property
    def frequency_data(self) -> FrequencyResponse:
        r = self.record

        def compute() -> FrequencyResponse:
            fr = _frequency_data(r.model, r.us, r.ys, r.nperseg)
            g = r.s_y / r.s_u
            g = g[0] if r.us.shape[0] == 1 else g
            return dataclasses.replace(fr, model=fr.model * g, empirical=fr.empirical * g)

        return self._cached("frequency_data", compute)

    @property
    def arx_model(self) -> ArxModel:

        """The plain model (coefficients and operating point only)."""
        if self.b.ndim == 1:  # the fields are already in ArxModel's form: copies, without the checks again
            return ArxModel._checked(self.order, self.a.copy(), self.b.copy(), self.delay, self.loss, self.dt,
                                     self.u_offset, self.y_offset)
        return ArxModel(self.order, self.a, self.b, self.delay, self.loss, self.dt, self.u_offset,
                        self.y_offset)

    def frequency_band(
        self, freq_hz: np.ndarray, z: float = 2.0, *, response: np.ndarray | None = None
    ) -> dict:
        """Magnitude and phase of :meth:`frequency_response` with a ``+- z sigma`` band from ``covariance``.

        First-order (delta-method) propagation: with ``g = d|H|/d theta`` and ``h = d arg H/d theta``
        (``dH/da_k = -H e^{-jwk} / A``, ``dH/db_ij = e^{-jw(nk_i + j)} / A``), ``sigma_|H|^2 = g^T P g`` and
        ``sigma_phase^2 = h^T P h``.

        Parameters
        ----------
        freq_hz : array_like
            Frequencies in Hz.
        z : float
            Band half-width in standard deviations.
        response : ndarray of complex, optional
            :meth:`frequency_response` at ``freq_hz`` if already computed (``frequency_data.model`` on its
            grid), shape ``(F,)`` or ``(F, n_inputs)``.

        Returns
        -------
        dict
            ``magnitude``, ``magnitude_std``, ``phase_rad``, ``phase_std_rad``: arrays ``(F,)`` or
            ``(F, n_inputs)`` (NaN std without a covariance), and ``z``.
        """
        f = np.atleast_1d(np.asarray(freq_hz, dtype=float))
        H = self.frequency_response(f) if response is None else np.asarray(response)
        H = H.reshape(f.size, self.n_inputs)
        mag = np.abs(H)
        ph = _unwrap(np.arctan2(H.imag, H.real))  # np.angle's own operation
        s_mag = np.full_like(mag, np.nan)
        s_ph = np.full_like(mag, np.nan)
        P = self.covariance
        if P is not None and np.all(np.isfinite(P)):
            na, nb = self.na, self.nb
            zinv = np.exp(-1j * (2.0 * np.pi * self.dt) * f)
            # A(e^{-jw}) = sum a_k z^-k by Horner's rule from zero (np.polyval's loop, without its wrapping)
            Aw = np.zeros_like(zinv)
            for ak in self.a[::-1]:
                Aw = Aw * zinv + ak
            # e^{-jwk} for k = 1..K by repeated products (complex powers cost 2x more)
            K = max(na, max(self.delays) + nb - 1, 1)
            zk = np.cumprod(np.broadcast_to(zinv[:, None], (f.size, K)), axis=1) / Aw[:, None]
            J = np.empty((f.size, na + nb), dtype=complex)
            for i, d in enumerate(self.delays):
                J[:, :na] = zk[:, :na] * -H[:, i : i + 1]  # dH/da_k
                # dH/db_ij (the other inputs' b do not move H_i: their columns of g and h are zero)
                J[:, na:] = zk[:, d - 1 : d + nb - 1] if d > 0 else np.column_stack(
                    [1.0 / Aw, zk[:, : nb - 1]])
                with np.errstate(divide="ignore", invalid="ignore"):
                    g = np.real(np.conj(H[:, i : i + 1]) / mag[:, i : i + 1] * J)
                    h = np.imag(J / H[:, i : i + 1])
                if self.n_inputs == 1:
                    Pi = P
                else:
                    cols = np.concatenate([np.arange(na), na + i * nb + np.arange(nb)])
                    Pi = P[np.ix_(cols, cols)]
                # g^T P g per frequency: one matrix product (a three-operand einsum took ms at order 20)
                s_mag[:, i] = np.sqrt(np.maximum(np.einsum("fi,fi->f", g @ Pi, g), 0.0))
                s_ph[:, i] = np.sqrt(np.maximum(np.einsum("fi,fi->f", h @ Pi, h), 0.0))
        one = self.b.ndim == 1
        pick = (lambda x: x[:, 0]) if one else (lambda x: x)
        return {"magnitude": pick(mag), "magnitude_std": pick(s_mag), "phase_rad": pick(ph),
                "phase_std_rad": pick(s_ph), "z": float(z)}

    def to_dict(self) -> dict:
        """JSON-ready summary: coefficients, std errors, poles, modes, fit and tests (no N-length arrays)."""
        d = ArxModel.to_dict(self)
        d.update(
            jsonable(
                {
                    "std_errors": self.std_errors,
                    "poles": list(self.poles),
                    "zeros": self.zeros,
                    "dc_gain": self.dc_gain,
                    "stable": self.is_stable,
                    "modes": self.modes,
                    "fit_percent": self.fit_percent,
                    "n_residuals": int(self.residuals.size),
                    "residual_std": _std(self.residuals) if self.residuals.size else None,
                    "residual_acf": self.residual_acf,
                    "acf_lags": self.acf_lags,
                    "acf_confidence": self.acf_confidence,
                    "whiteness": self.whiteness,
                    "cross_correlation": self.cross_correlation,
                    "residual_input_ccf": self.residual_input_ccf,
                }
            )
        )
        d["frequency_response"] = self.frequency_data.to_dict()  # JSON values already: not walked again
        return d

    def response_length(self) -> int:
        """Samples of the step/impulse curves: about 8 time constants of the slowest pole (50..4096)."""
        r = float(np.max(np.abs(self.poles))) if self.na else 0.0
        tau = -1.0 / np.log(r) if 0.0 < r < 1.0 else (1.0 if r == 0.0 else 25.0)
        return int(min(max(8.0 * tau + max(self.delays) + self.nb, 50), 4096))

    def curves(self) -> dict:
        """The model's curves in the service's shape (``name``, ``x_label``, ``x``, ``series``, ``units``).

        Returns
        -------
        dict
            ``simulation``, ``residuals``, ``residual_acf``, ``residual_input_ccf``, ``frequency_response``
            (with the model's ``+-2 sigma`` band), ``step_response``, ``impulse_response``.
        """
        fr = self.frequency_data
        n = self.acf_lags.size
        band = np.full(n, self.acf_confidence)
        cband = band[: self.ccf_lags.size]
        names = [""] if self.n_inputs == 1 else [f"_u{i}" for i in range(self.n_inputs)]
        freq: dict = {}
        units = {"frequency_hz": "Hz"}
        b = self.frequency_band(fr.frequency_hz, response=fr.model)
        with np.errstate(divide="ignore", invalid="ignore"):
            for i, s in enumerate(names):
                def col(x: np.ndarray, i: int = i) -> np.ndarray:
                    return x if x.ndim == 1 else x[:, i]

                mag, sd = col(b["magnitude"]), col(b["magnitude_std"])
                ph, sp = np.degrees(col(b["phase_rad"])), np.degrees(col(b["phase_std_rad"]))
                freq.update({
                    f"model_magnitude_db{s}": 20 * np.log10(mag),
                    f"model_magnitude_db_upper{s}": 20 * np.log10(mag + 2 * sd),
                    f"model_magnitude_db_lower{s}": 20 * np.log10(np.maximum(mag - 2 * sd, 0.0)),
                    f"empirical_magnitude_db{s}": 20 * np.log10(np.abs(col(fr.empirical))),
                    f"model_phase_deg{s}": ph,
                    f"model_phase_deg_upper{s}": ph + 2 * sp,
                    f"model_phase_deg_lower{s}": ph - 2 * sp,
                    f"empirical_phase_deg{s}": np.degrees(np.arctan2(col(fr.empirical).imag,
                                                                     col(fr.empirical).real)),
                    f"coherence{s}": col(fr.coherence),
                })
        for k in freq:
            if "magnitude" in k:
                units[k] = "dB"
            elif "phase" in k:
                units[k] = "deg"
        n_resp = self.response_length()
        t, step = self.step_response(n_resp)
        _, imp = self.impulse_response(n_resp)
        step2, imp2 = np.reshape(step, (n_resp, -1)), np.reshape(imp, (n_resp, -1))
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
            "frequency_response": {"name": "frequency_response", "x_label": "frequency_hz",
                                   "x": fr.frequency_hz, "series": freq, "units": units},
            "step_response": {"name": "step_response", "x_label": "time", "x": t,
                              "series": {f"step{s}": step2[:, i] for i, s in enumerate(names)},
                              "units": {"time": "s"}},
            "impulse_response": {"name": "impulse_response", "x_label": "time", "x": t,
                                 "series": {f"impulse{s}": imp2[:, i] for i, s in enumerate(names)},
                                 "units": {"time": "s"}},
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


def simulation_fit_percent(y: np.ndarray, y_sim: np.ndarray, *, diverged_as_nan: bool = False) -> float:
    """Normalised fit of a simulated output, ``100 (1 - ||y - y_sim|| / ||y - mean(y)||)`` in %.

    MATLAB's ``compare`` (NRMSE) fit.

    Parameters
    ----------
    y : ndarray
        Measured output.
    y_sim : ndarray
        Simulated output, same length.
    diverged_as_nan : bool
        Report a diverged simulation (non-finite, or an error beyond ``1e6`` times the output's spread)
        as ``nan`` instead of a meaningless large negative number.

    Returns
    -------
    float
        100 for a perfect simulation, 0 for one no better than the mean, ``nan`` for a constant ``y``.
    """
    y = np.asarray(y, dtype=float)
    # the 2-norms as np.linalg.norm forms them for a 1-D real array (sqrt of the dot product)
    d = y - y.mean()
    den = math.sqrt(d.dot(d))
    if not den > 0:
        return float("nan")
    with np.errstate(over="ignore", invalid="ignore"):
        d = y - np.asarray(y_sim, dtype=float)
        err = np.sqrt(d.dot(d))
    if diverged_as_nan and (not np.isfinite(err) or err > 1e6 * den):
        return float("nan")
    return float(100.0 * (1.0 - err / den))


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
    covariance: np.ndarray | None = None,
    lags: int = 25,
    alpha: float = 0.01,
    t0: float = 0.0,
    nperseg: int | None = None,
) -> ArxFit:
    """Validate an ARX model on a record: residual tests, simulation fit, model vs empirical response.

    The diagnostics are computed on first use (see :class:`ArxFit`), in units of each channel's RMS about the
    model's operating point, so no record scale overflows; the model's own residual definition is used
    (``FmlsModel``: the white ``C (A y - B u)``).

    Parameters
    ----------
    model : ArxModel
        The model (``dt`` sets the time and frequency axes).
    u : array_like, shape (N,) or (N, n_inputs)
        Input, in the units the model takes (its ``u_offset`` is removed).
    y : array_like, shape (N,)
        Output, in the same units.
    std_errors : dict, optional
        ``{"a": ..., "b": ...}`` from the estimator (NaN arrays if not given).
    covariance : ndarray, optional
        Parameter covariance (see :class:`ArxFit`).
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
    y = np.asarray(y, dtype=float)
    du = model._inputs(u)  # (n_inputs, N) deviations
    dy = y - model.y_offset if model.y_offset else y
    s_u = np.array([rms_scale(d) for d in du])
    s_y = rms_scale(dy)
    return scaled_fit(model, du / s_u[:, None], dy / s_y, s_u, s_y, std_errors=std_errors,
                      covariance=covariance, lags=lags, alpha=alpha, t0=t0, nperseg=nperseg)


def scaled_fit(
    model: ArxModel,
    us: np.ndarray,
    ys: np.ndarray,
    s_u: np.ndarray,
    s_y: float,
    *,
    std_errors: dict | None = None,
    covariance: np.ndarray | None = None,
    lags: int = 25,
    alpha: float = 0.01,
    t0: float = 0.0,
    nperseg: int | None = None,
) -> ArxFit:
    """:func:`fit_diagnostics` of a record already in RMS units about the model's operating point.

    Parameters
    ----------
    model : ArxModel
        The model in record units.
    us : ndarray, shape (n_inputs, N)
        ``(u - u_offset) / s_u`` per input.
    ys : ndarray, shape (N,)
        ``(y - y_offset) / s_y``.
    s_u : ndarray, shape (n_inputs,)
        Input scales.
    s_y : float
        Output scale.
    std_errors, covariance, lags, alpha, t0, nperseg
        As :func:`fit_diagnostics`.

    Returns
    -------
    ArxFit
    """
    s_u = np.atleast_1d(np.asarray(s_u, dtype=float))
    # the model of the scaled record: b_i -> b_i s_u_i / s_y, no offsets (a subclass keeps its extra fields)
    b = (model.b_rows * (s_u / s_y)[:, None]).reshape(model.b.shape)
    scaled = dataclasses.replace(model, b=b, u_offset=0.0 if model.b.ndim == 1 else np.zeros(s_u.size),
                                 y_offset=0.0, loss=model.loss / s_y**2)
    rec = _Record(model=scaled, us=us, ys=ys, s_u=s_u, s_y=float(s_y), lags=int(lags), alpha=float(alpha),
                  t0=float(t0), nperseg=nperseg or _welch_segment(ys.size))
    if std_errors is None:
        std_errors = {"a": np.full(model.na, np.nan), "b": np.full(model.b.shape, np.nan)}
    fields = {f.name: getattr(model, f.name) for f in dataclasses.fields(ArxModel) if f.init}
    return ArxFit(
        **fields,
        std_errors={k: np.asarray(v, dtype=float) for k, v in std_errors.items()},
        covariance=None if covariance is None else np.asarray(covariance, dtype=float),
        record=rec,
    )


def rms_scale(x: np.ndarray) -> float:
    """Root mean square of ``x`` without overflow or underflow (scaled by ``max |x|`` first, so the digits
    are the same at any scale of the record); 1 for an all-zero ``x``.

    Parameters
    ----------
    x : ndarray
        Samples.

    Returns
    -------
    float
    """
    m = float(np.max(np.abs(x))) if x.size else 0.0
    if not m > 0 or not np.isfinite(m):
        return 1.0
    z = x / m
    return m * float(np.sqrt((z @ z) / x.size))


def _frequency_data(model: ArxModel, du: np.ndarray, dy: np.ndarray, nperseg: int) -> FrequencyResponse:
    """The model's response and the Welch H1 estimate ``P_uy / P_uu`` of each input on one grid."""
    h1s, cohs = [], []
    for i in range(du.shape[0]):
        f, Puu, Pyy, Puy = welch_spectra(du[i], dy, nperseg, model.dt)
        with np.errstate(divide="ignore", invalid="ignore"):
            h1s.append(np.where(Puu > 0, Puy / Puu, np.nan + 0j))
            cohs.append(np.where((Puu > 0) & (Pyy > 0), np.abs(Puy) ** 2 / (Puu * Pyy), np.nan))
    one = du.shape[0] == 1
    return FrequencyResponse(frequency_hz=f, model=model.frequency_response(f),
                             empirical=h1s[0] if one else np.column_stack(h1s),
                             coherence=cohs[0] if one else np.column_stack(cohs), nperseg=nperseg)
