"""Excitation signals: maximal-length binary sequences (m-sequences, PRBS) and Schroeder multisines.

The FMLS paper (paper 001) excites the plant with a periodic binary m-sequence: its periodic
autocorrelation is two-valued (``a^2`` at lag 0, ``-a^2 / N_p`` elsewhere), which is what gives the
closed form of ``R_uu^-1`` (paper 001, eq 12) used by :func:`sysid.fmls`.

- :func:`prbs` -- an m-sequence from a ``bits``-bit linear feedback shift register (3 to 24 bits),
  mapped to ``offset +- amplitude``, each chip held for ``clock`` samples, repeated ``periods`` times.
- :func:`multisine` -- a periodic sum of cosines on chosen FFT bins with Schroeder's phases
  ``phi_k = -pi k (k - 1) / K`` (Schroeder 1970), which keep the crest factor low (about 1.5 - 1.9
  for a flat amplitude spectrum of 10 or more lines) compared with zero phases (``sqrt(2 K)``).

The register sequence itself comes from :func:`scipy.signal.max_len_seq` (a Fibonacci LFSR with
scipy's table of primitive feedback taps); the tests check period, balance and the two-valued
autocorrelation for every register length.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.signal

from sysid._jsonable import jsonable
from sysid._validation import choice, integer, number

__all__ = [
    "MIN_BITS",
    "MAX_BITS",
    "Multisine",
    "Prbs",
    "crest_factor",
    "mls_bits",
    "multisine",
    "prbs",
]

MIN_BITS = 3
MAX_BITS = 24


def mls_bits(bits: int) -> np.ndarray:
    """One period of the maximal-length 0/1 sequence of a ``bits``-bit register.

    Parameters
    ----------
    bits : int
        Register length, 3 to 24. The period is ``2**bits - 1``.

    Returns
    -------
    ndarray of int8
        ``2**bits - 1`` values in {0, 1}; ``2**(bits-1)`` ones and ``2**(bits-1) - 1`` zeros. The
        register starts from the all-ones state.
    """
    bits = integer("bits", bits, minimum=MIN_BITS, maximum=MAX_BITS)
    seq, _ = scipy.signal.max_len_seq(bits)
    return np.asarray(seq, dtype=np.int8)


@dataclass(frozen=True, eq=False)
class Prbs:
    """A periodic binary maximal-length sequence as a sampled input signal.

    Attributes
    ----------
    u : ndarray
        The samples: ``offset + amplitude`` where the register bit is 1, ``offset - amplitude`` where
        it is 0; length ``periods * period_samples``.
    bits : int
        Register length.
    amplitude : float
        Half the peak-to-peak value ``a``.
    offset : float
        Mean level around which the signal switches.
    clock : int
        Samples per register chip (clock period in samples).
    periods : int
        Number of whole periods in ``u``.
    period_chips : int
        ``N_p = 2**bits - 1``.
    """

    u: np.ndarray
    bits: int
    amplitude: float
    offset: float
    clock: int
    periods: int
    period_chips: int

    @property
    def period_samples(self) -> int:
        """Period in samples, ``N_p * clock``."""
        return self.period_chips * self.clock

    @property
    def n_samples(self) -> int:
        """Total length of ``u``."""
        return int(self.u.size)

    def time(self, dt: float = 1.0, t0: float = 0.0) -> np.ndarray:
        """Sample times ``t0 + k dt`` in seconds.

        Parameters
        ----------
        dt : float
            Sample time in seconds.
        t0 : float
            Time of the first sample.

        Returns
        -------
        ndarray
            Times, same length as ``u``.
        """
        return t0 + dt * np.arange(self.u.size)

    def to_dict(self, include_samples: bool = True) -> dict:
        """JSON-ready description (and the samples unless ``include_samples`` is False)."""
        d = {
            "kind": "prbs",
            "bits": self.bits,
            "amplitude": self.amplitude,
            "offset": self.offset,
            "clock": self.clock,
            "periods": self.periods,
            "period_chips": self.period_chips,
            "period_samples": self.period_samples,
            "n_samples": self.n_samples,
        }
        if include_samples:
            d["u"] = self.u
        return jsonable(d)


def prbs(
    bits: int,
    *,
    amplitude: float = 1.0,
    clock: int = 1,
    periods: int = 1,
    offset: float = 0.0,
) -> Prbs:
    """Maximal-length binary sequence (m-sequence / PRBS) as a sampled, periodic input.

    Parameters
    ----------
    bits : int
        Shift-register length, 3 to 24; one period has ``N_p = 2**bits - 1`` chips.
    amplitude : float
        ``a > 0``: the signal takes the values ``offset +- a``.
    clock : int
        Clock period in samples (each chip is held for ``clock`` samples), ``>= 1``.
    periods : int
        Number of whole periods, ``>= 1``.
    offset : float
        Level the signal switches around.

    Returns
    -------
    Prbs
        The samples and their description. With ``clock = 1`` and ``offset = 0`` the periodic
        autocorrelation is ``a^2`` at lag 0 and ``-a^2 / N_p`` at every other lag (paper 001, the
        basis of eq 12).
    """
    bits = integer("bits", bits, minimum=MIN_BITS, maximum=MAX_BITS)
    clock = integer("clock", clock, minimum=1)
    periods = integer("periods", periods, minimum=1)
    amplitude = number("amplitude", amplitude, minimum=0, open_low=True)
    offset = number("offset", offset)
    chips = mls_bits(bits)
    one = offset + amplitude * (2.0 * chips.astype(float) - 1.0)
    if clock > 1:
        one = np.repeat(one, clock)
    u = np.tile(one, periods) if periods > 1 else one
    u.flags.writeable = False
    return Prbs(
        u=u,
        bits=bits,
        amplitude=amplitude,
        offset=offset,
        clock=clock,
        periods=periods,
        period_chips=2**bits - 1,
    )


def crest_factor(x: np.ndarray) -> float:
    """Crest factor ``max|x - mean| / rms(x - mean)``.

    Parameters
    ----------
    x : array_like
        Signal samples (one period for a periodic signal).

    Returns
    -------
    float
        Peak-to-RMS ratio (``sqrt(2)`` for one sine, 1 for a binary signal).
    """
    x = np.asarray(x, dtype=float)
    x = x - x.mean()
    rms = float(np.sqrt(np.mean(x * x)))
    return float(np.max(np.abs(x)) / rms) if rms > 0 else float("nan")


@dataclass(frozen=True, eq=False)
class Multisine:
    """A periodic multisine ``u(t) = sum_k A cos(2 pi k t / P + phi_k)`` on FFT bins ``k``.

    Attributes
    ----------
    u : ndarray
        Samples, ``periods * period_samples`` long.
    period_samples : int
        ``P``, samples per period.
    periods : int
        Number of whole periods.
    harmonics : ndarray of int
        Excited bins ``k`` (frequency ``k / (P dt)``).
    phases : ndarray
        ``phi_k`` in radians.
    dt : float
        Sample time in seconds.
    rms : float
        RMS value of ``u``.
    crest_factor : float
        Peak / RMS of one period.
    phase_rule : str
        ``"schroeder"``, ``"zero"`` or ``"random"``.
    """

    u: np.ndarray
    period_samples: int
    periods: int
    harmonics: np.ndarray
    phases: np.ndarray
    dt: float
    rms: float
    crest_factor: float
    phase_rule: str

    @property
    def frequencies_hz(self) -> np.ndarray:
        """Excited frequencies in Hz, ``k / (P dt)``."""
        return self.harmonics / (self.period_samples * self.dt)

    def to_dict(self, include_samples: bool = True) -> dict:
        """JSON-ready description (and the samples unless ``include_samples`` is False)."""
        d = {
            "kind": "multisine",
            "period_samples": self.period_samples,
            "periods": self.periods,
            "dt": self.dt,
            "frequencies_hz": self.frequencies_hz,
            "phases": self.phases,
            "rms": self.rms,
            "crest_factor": self.crest_factor,
            "phase_rule": self.phase_rule,
        }
        if include_samples:
            d["u"] = self.u
        return jsonable(d)


def multisine(
    period_samples: int,
    *,
    f_min_hz: float | None = None,
    f_max_hz: float | None = None,
    harmonics: np.ndarray | list[int] | None = None,
    dt: float = 1.0,
    rms: float = 1.0,
    periods: int = 1,
    phase_rule: str = "schroeder",
    seed: int | None = None,
) -> Multisine:
    """Periodic flat-spectrum multisine with Schroeder phases (low crest factor).

    Parameters
    ----------
    period_samples : int
        ``P``, samples per period (``>= 4``); the frequency grid is ``k / (P dt)``.
    f_min_hz, f_max_hz : float, optional
        Excited band; every grid frequency in ``[f_min_hz, f_max_hz]`` above DC and below Nyquist is
        excited. Defaults: the first bin to the last bin below Nyquist.
    harmonics : array_like of int, optional
        Explicit bins ``k`` (``1 <= k < P/2``) instead of a band.
    dt : float
        Sample time in seconds.
    rms : float
        RMS value of the result.
    periods : int
        Number of whole periods.
    phase_rule : {"schroeder", "zero", "random"}
        ``schroeder``: ``phi_k = -pi k (k - 1) / K`` over the ``K`` excited lines (k counted 1..K);
        ``zero`` (worst case, crest ``sqrt(2K)``) and ``random`` (uniform, ``seed``) for comparison.
    seed : int, optional
        Seed for ``phase_rule="random"``.

    Returns
    -------
    Multisine
        Samples and description.
    """
    P = integer("period_samples", period_samples, minimum=4)
    periods = integer("periods", periods, minimum=1)
    dt = number("dt", dt, minimum=0, open_low=True)
    rms = number("rms", rms, minimum=0, open_low=True)
    phase_rule = choice("phase_rule", phase_rule, ("schroeder", "zero", "random"))
    kmax = (P - 1) // 2  # strictly below Nyquist
    if harmonics is not None:
        k = np.unique(np.asarray(harmonics, dtype=int))
        if k.size == 0 or k[0] < 1 or k[-1] > kmax:
            raise ValueError(f"harmonics must lie in 1..{kmax} for period_samples={P}")
    else:
        df = 1.0 / (P * dt)
        lo = 1 if f_min_hz is None else max(1, int(np.ceil(f_min_hz / df - 1e-9)))
        hi = kmax if f_max_hz is None else min(kmax, int(np.floor(f_max_hz / df + 1e-9)))
        if hi < lo:
            raise ValueError(
                f"no grid frequency in [{f_min_hz}, {f_max_hz}] Hz: the grid step is {df:g} Hz and "
                f"Nyquist is {0.5 / dt:g} Hz; lengthen period_samples or widen the band"
            )
        k = np.arange(lo, hi + 1)
    K = k.size
    idx = np.arange(1, K + 1)
    if phase_rule == "schroeder":
        phases = -np.pi * idx * (idx - 1) / K
    elif phase_rule == "zero":
        phases = np.zeros(K)
    else:
        phases = np.random.default_rng(seed).uniform(-np.pi, np.pi, K)
    spec = np.zeros(P // 2 + 1, dtype=complex)
    spec[k] = np.exp(1j * phases)
    one = np.fft.irfft(spec, n=P)
    one *= rms / np.sqrt(np.mean(one * one))
    cf = crest_factor(one)
    u = np.tile(one, periods) if periods > 1 else one
    u.flags.writeable = False
    return Multisine(
        u=u,
        period_samples=P,
        periods=periods,
        harmonics=k,
        phases=np.mod(phases + np.pi, 2 * np.pi) - np.pi,
        dt=dt,
        rms=rms,
        crest_factor=cf,
        phase_rule=phase_rule,
    )
