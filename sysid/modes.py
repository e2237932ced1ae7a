"""Modal parameters (frequency, damping) of discrete- and continuous-time poles.

Shared by every method that returns modes: the order sweep and FMLS (discrete ARX poles), the LP check
(continuous-time poles) and the closed-loop subspace tracker (eigenvalues of A(k)).

Conventions (DESIGN.md): frequencies in Hz, damping as a ratio. For a pole pair
``lambda = exp((-zeta w_n +- j w_d) dt)`` (discrete) or ``s = -zeta w_n +- j w_d`` (continuous):

- ``frequency_hz`` is the *damped* frequency ``w_d / 2 pi``,
- ``natural_frequency_hz`` is ``w_n / 2 pi`` (what MATLAB's ``damp`` calls the natural frequency),
- ``damping_ratio`` is ``zeta = -Re(s) / |s|``.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

__all__ = ["Mode", "continuous_poles", "modes_from_poles"]


@dataclass(frozen=True)
class Mode:
    """One complex pole pair (or one real pole, with ``frequency_hz == 0``)."""

    frequency_hz: float
    natural_frequency_hz: float
    damping_ratio: float
    pole: complex

    def to_dict(self) -> dict:
        """JSON-ready mode; the pole as ``{"real", "imag"}``."""
        # the fields as dataclasses.asdict lists them (without its deep copy of each value)
        d = {f.name: getattr(self, f.name) for f in fields(self)}
        d["pole"] = {"real": float(self.pole.real), "imag": float(self.pole.imag)}
        return d


def continuous_poles(poles: np.ndarray, dt: float | None) -> np.ndarray:
    """Map poles to the s-plane: ``s = log(z) / dt`` for discrete poles, identity when ``dt is None``.

    Parameters
    ----------
    poles : array_like of complex
        z-plane poles (``dt`` given) or s-plane poles (``dt=None``).
    dt : float or None
        Sample time in seconds.

    Returns
    -------
    ndarray of complex
        s-plane poles in rad/s. A pole at z = 0 maps to ``-inf``.
    """
    p = np.asarray(poles, dtype=complex)
    if dt is None:
        return p
    with np.errstate(divide="ignore"):
        return np.log(p) / dt


def modes_from_poles(poles: np.ndarray, dt: float | None, *, include_real: bool = False) -> list[Mode]:
    """Frequency and damping of each complex pole pair, sorted by frequency.

    Parameters
    ----------
    poles : array_like of complex
        z-plane poles when ``dt`` is given, s-plane poles when ``dt is None``.
    dt : float or None
        Sample time in seconds for discrete poles.
    include_real : bool
        Also list real poles (as modes of zero damped frequency).

    Returns
    -------
    list of Mode
        One entry per pair (the member with positive imaginary part), sorted by ``frequency_hz``.
    """
    s = continuous_poles(poles, dt)
    modes: list[Mode] = []
    for z, sk in zip(np.asarray(poles, dtype=complex), s, strict=True):
        if not np.isfinite(sk):
            continue
        is_complex = abs(sk.imag) > 1e-9 * max(1.0, abs(sk))
        if is_complex and sk.imag < 0:
            continue  # the conjugate carries the pair
        if not is_complex and not include_real:
            continue
        wn = abs(sk)
        zeta = -sk.real / wn if wn > 0 else 1.0
        modes.append(
            Mode(
                frequency_hz=float(abs(sk.imag) / (2 * np.pi)),
                natural_frequency_hz=float(wn / (2 * np.pi)),
                damping_ratio=float(zeta),
                pole=complex(z),
            )
        )
    modes.sort(key=lambda m: (m.frequency_hz, m.natural_frequency_hz))
    return modes
