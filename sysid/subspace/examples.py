"""Simulations of the paper's two examples (section 3), with the choices made where the text is garbled.

Both are closed loops ``x(k+1) = A(k) x + B(k) u``, ``y = C x``, ``u = r - F y`` (eq 1) with a constant
LQR output-feedback gain ``F`` designed on the system at ``t = 0``, simulated exactly in discrete time
(zero-order hold of the frozen continuous model at each sample). The truth at sample ``k`` is the set of
eigenvalues of the frozen closed-loop ``A_cl(k) = A_d(k) - B_d(k) F C``.

Noise: white Gaussian measurement noise added to the *recorded* outputs with, per output channel,
``std(noise) = std(clean output) / SNR`` (eq 22 read as the issue states it). The controller acts on
the clean signal, so the noise does not circulate in the loop (the paper does not say; this is the
reading in which the closed-loop model from r to y is the system being identified).

Two-link arm (after Liu 1997), eq 23 ``M phi'' + E phi' + K(t) phi = Bq u``:

- ``M``: the printed off-diagonal ``(a1 + mu2 l r2) cos(dphi0)`` is garbled; the uniform-link model it
  comes from has ``a2 cos(dphi0)`` there (``a2 = m l^2 / 2`` is defined and otherwise unused). With
  ``phi10 = 0, phi20 = 90 deg`` the cosine is 0 either way, so ``M = diag(4/3, 1/3) m l^2``.
- ``a4 = k1 + k2 - 3/2 m g l sin(phi10)``, ``a5 = k2 - 1/2 m g l sin(phi20)`` (the text's ``m l^2 g``
  is the same number for ``l = 1``).
- ``f(t)``: printed ``f0 - df sin(pi (t - 0.5) / 6)`` on ``15 < t <= 80``, which jumps at both ends. Read
  as ``f0 - df sin(pi (t - 15) / 26)``: zero at ``t = 15`` and exactly ``-df`` at ``t = 80`` (``65/26 =
  2.5``), so ``f`` is continuous and matches the ``f0 - df`` that follows; 1.25 periods of a
  "periodic change" (the abstract's words). ``f0 = 20 N``, ``df = 10 N``.
- ``C = I`` (``y = x``: both angles and rates), ``Bq = [[1, -1], [0, 1]]`` (``u = [u1 - u2, u2]``).
- LQR: discrete LQR on the ``t = 0`` model with ``Q = I_4``, ``R = I_2`` (not given in the paper);
  with ``C = I`` output feedback is state feedback.
- ``r``: two independent unit-variance white Gaussian reference torques.

Two-DOF spring-mass (after Yang et al. 2012): masses 1 kg, dampers ``E1 = 1``, ``E2 = 0.8`` N s/m,
``K2 = 2000`` N/m, ``K1`` jumping 1000 / 500 / 1000 / 500 N/m at t = 0.3, 0.8, 1.6 s, chain
wall-K1-m1-K2-m2; random forces on both masses, both displacements measured (``m = 2 < n = 4``).
LQR output feedback (``u = -F y`` with ``y`` the displacements only) is a static-output-feedback LQR:
``F`` minimises the discrete LQR cost ``trace(P)`` with ``Q = I_4``, ``R = 1e-2 I_2`` on the ``t = 0``
model (Levine-Athans cost, solved numerically from ``F = 0``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np
from scipy.linalg import expm, solve_discrete_are, solve_discrete_lyapunov
from scipy.optimize import minimize

__all__ = ["PAPER_TABLE2", "ClosedLoopRecord", "spring_mass", "two_link_arm", "two_link_arm_ensemble",
           "two_link_arm_ramp"]

G_ACC = 9.81

# The paper's Table 2: MAPE % of w_d1, zeta1, w_d2, zeta2 on the two-link arm, by SNR (None = noise-free)
PAPER_TABLE2 = {None: (2.8403, 9.7853, 1.3573, 4.7642), 100: (3.3434, 11.6785, 1.9344, 6.3567),
                50: (3.7443, 22.3465, 2.3689, 6.9557), 30: (4.1446, 26.4785, 2.5853, 9.6801)}


@dataclass(frozen=True)
class ClosedLoopRecord:
    """A simulated closed-loop record with its truth.

    Attributes
    ----------
    dt : float
        Sample time, s.
    r, y, u : ndarray
        Reference (N x r), measured output (N x m, with noise), plant input ``u = r - F y_clean``.
    y_clean : ndarray
        Output without noise.
    feedback : ndarray
        The gain ``F`` (r x m).
    poles : ndarray, shape (N, n)
        Eigenvalues of the frozen discrete closed-loop ``A_cl(k)``.
    open_loop_poles : ndarray, shape (N, n)
        Eigenvalues of the frozen discrete plant ``A_d(k)``.
    """

    dt: float
    r: np.ndarray
    y: np.ndarray
    u: np.ndarray
    y_clean: np.ndarray
    feedback: np.ndarray
    poles: np.ndarray
    open_loop_poles: np.ndarray
    info: dict = field(default_factory=dict)

    @property
    def time(self) -> np.ndarray:
        """Sample times, s."""
        return np.arange(self.r.shape[0]) * self.dt

    def true_modes(self, open_loop: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """Per-sample damped frequency (Hz) and damping ratio of the truth, modes sorted by frequency."""
        from sysid.subspace.realisation import pole_modes

        p = self.open_loop_poles if open_loop else self.poles
        fd, _, z = pole_modes(p, self.dt)
        upper = p.imag > 0
        fd = np.where(upper, fd, np.nan)
        z = np.where(upper, z, np.nan)
        order = np.argsort(np.where(np.isnan(fd), np.inf, fd), axis=1)
        fd = np.take_along_axis(fd, order, axis=1)
        z = np.take_along_axis(z, order, axis=1)
        nm = p.shape[1] // 2
        return fd[:, :nm], z[:, :nm]

    def modal_mape(self, frequency_hz: np.ndarray, damping_ratio: np.ndarray,
                   skip: float = 0.05) -> np.ndarray:
        """MAPE % of tracked closed-loop modes against the truth, as the paper's Table 2 (eq 24).

        Parameters
        ----------
        frequency_hz, damping_ratio : ndarray, shape (N, modes)
            Estimates per sample (e.g. ``SubspaceResult.frequency_hz`` / ``damping_ratio``).
        skip : float
            Fraction of the first samples left out (the tracker settling).

        Returns
        -------
        ndarray, shape (2 modes,)
            ``[w_d1, zeta1, w_d2, zeta2, ...]``; NaN if an estimate is NaN after the skipped part.
        """
        fd, z = self.true_modes()
        s = int(len(self.r) * skip)
        f_err = 100 * np.mean(np.abs(frequency_hz[s:] - fd[s:]) / fd[s:], axis=0)
        z_err = 100 * np.mean(np.abs(damping_ratio[s:] - z[s:]) / z[s:], axis=0)
        return np.column_stack([f_err, z_err]).ravel()


def _zoh(Ac: np.ndarray, Bc: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    n, r = Bc.shape
    Mx = np.zeros((n + r, n + r))
    Mx[:n, :n] = Ac
    Mx[:n, n:] = Bc
    E = expm(Mx * dt)
    return E[:n, :n], E[:n, n:]


def _simulate(Acl: np.ndarray, Bd: np.ndarray, C: np.ndarray, r: np.ndarray) -> np.ndarray:
    """x(k+1) = Acl(k) x + Bd(k) r(k), y = C x, x(0) = 0; Acl/Bd per sample (N, n, n)/(N, n, r)."""
    N = r.shape[0]
    n = Acl.shape[1]
    x = np.zeros(n)
    X = np.empty((N, n))
    for k in range(N):
        X[k] = x
        x = Acl[k] @ x + Bd[k] @ r[k]
    return X @ C.T


def _noisy(y: np.ndarray, snr: float | None, rng: np.random.Generator) -> np.ndarray:
    if snr is None or not np.isfinite(snr):
        return y.copy()
    return y + rng.standard_normal(y.shape) * (y.std(axis=0) / snr)


def _frozen_closed_loop(
    Ad: np.ndarray, Bd: np.ndarray, C: np.ndarray, F: np.ndarray
) -> tuple[np.ndarray, ...]:
    """``(Ad, Bd, A_cl, C, F, poles, open_loop_poles)`` with ``A_cl(k) = A_d(k) - B_d(k) F C``, read-only."""
    Acl = Ad - Bd @ (F @ C)
    poles = np.linalg.eigvals(Acl)
    ol = np.linalg.eigvals(Ad)
    for a in (Ad, Bd, Acl, poles, ol, F):
        a.setflags(write=False)
    return Ad, Bd, Acl, C, F, poles, ol


def _closed_loop_record(system: tuple[np.ndarray, ...], example: str, seed: int, snr: float | None,
                        n_samples: int, dt: float) -> ClosedLoopRecord:
    """One experiment on a frozen closed loop: white unit-variance references, noisy recorded outputs."""
    Ad, Bd, Acl, C, F, poles, ol = system
    rng = np.random.default_rng(seed)
    r = rng.standard_normal((n_samples, 2))
    y_clean = _simulate(Acl, Bd, C, r)
    y = _noisy(y_clean, snr, rng)
    u = r - y_clean @ F.T
    return ClosedLoopRecord(dt=dt, r=r, y=y, u=u, y_clean=y_clean, feedback=np.array(F), poles=poles,
                            open_loop_poles=ol, info={"example": example, "snr": snr, "seed": seed})


# --------------------------------------------------------------------------------------------- arm
def arm_force(t: np.ndarray, f0: float = 20.0, df: float = 10.0) -> np.ndarray:
    """End force f(t), N (see module doc for the reading of the garbled formula).

    Parameters
    ----------
    t : array_like
        Times, s.
    f0, df : float
        Force before the change and its amplitude, N.

    Returns
    -------
    ndarray
        ``f0`` up to 15 s, ``f0 - df sin(pi (t - 15) / 26)`` up to 80 s, ``f0 - df`` after.
    """
    t = np.asarray(t, dtype=float)
    mid = f0 - df * np.sin(np.pi * (t - 15.0) / 26.0)
    return np.where(t <= 15.0, f0, np.where(t <= 80.0, mid, f0 - df))


def _arm_continuous(f: float) -> tuple[np.ndarray, np.ndarray]:
    m, l, d1, d2, k1, k2 = 1.0, 1.0, 0.8, 0.8, 80.0, 80.0
    phi10, phi20, phi3 = 0.0, np.pi / 2, np.pi / 2
    a1, a2, a3 = 4 / 3 * m * l**2, 0.5 * m * l**2, 1 / 3 * m * l**2
    a4 = k1 + k2 - 1.5 * m * l * G_ACC * np.sin(phi10)
    a5 = k2 - 0.5 * m * l * G_ACC * np.sin(phi20)
    c0 = np.cos(phi10 - phi20)
    Mm = np.array([[a1, a2 * c0], [a2 * c0, a3]])
    K = np.array([[a4 - f * l * np.cos(phi10 - phi3), -k2], [-k2, a5 - f * l * np.cos(phi20 - phi3)]])
    E = np.array([[d1 + d2, -d2], [-d2, d2]])
    Bq = np.array([[1.0, -1.0], [0.0, 1.0]])
    Mi = np.linalg.inv(Mm)
    Ac = np.block([[np.zeros((2, 2)), np.eye(2)], [-Mi @ K, -Mi @ E]])
    Bc = np.vstack([np.zeros((2, 2)), Mi @ Bq])
    return Ac, Bc


def arm_ramp_force(t: np.ndarray) -> np.ndarray:
    """End force ramped 20 -> 10 N at a constant rate over 10-40 s, N: a drift whose tracking lag is
    ``(truth - estimate) / (d truth / dk)`` samples (``bench/subspace.py lag``, the ramp tests)."""
    return np.clip(20.0 - 10.0 * (np.asarray(t, dtype=float) - 10.0) / 30.0, 10.0, 20.0)


@lru_cache(maxsize=4)
def _arm_system(n_samples: int, dt: float, ramp: bool = False):
    t = np.arange(n_samples) * dt
    f = arm_ramp_force(t) if ramp else arm_force(t)
    Ad = np.empty((n_samples, 4, 4))
    Bd = np.empty((n_samples, 4, 2))
    cache: dict[float, tuple[np.ndarray, np.ndarray]] = {}
    for k, fk in enumerate(f):
        key = round(float(fk), 12)
        if key not in cache:
            cache[key] = _zoh(*_arm_continuous(fk), dt)
        Ad[k], Bd[k] = cache[key]
    A0, B0 = Ad[0], Bd[0]
    Q, R = np.eye(4), np.eye(2)
    P = solve_discrete_are(A0, B0, Q, R)
    F = np.linalg.solve(R + B0.T @ P @ B0, B0.T @ P @ A0)
    C = np.eye(4)
    return _frozen_closed_loop(Ad, Bd, C, F)


def two_link_arm(seed: int = 0, *, snr: float | None = None, n_samples: int = 10_000,
                 dt: float = 0.01) -> ClosedLoopRecord:
    """The two-link arm under LQR output feedback with a time-varying end force (paper's Fig. 3-5).

    Parameters
    ----------
    seed : int
        Seed of the reference and noise.
    snr : float, optional
        Per-output SNR = std(clean) / std(noise); None for noise-free.
    n_samples : int
        Number of samples (10 000 = 100 s at dt = 0.01 s in the paper).
    dt : float
        Sample time, s.

    Returns
    -------
    ClosedLoopRecord
    """
    system = _arm_system(int(n_samples), float(dt))
    return _closed_loop_record(system, "two_link_arm", seed, snr, n_samples, dt)


def two_link_arm_ramp(seed: int = 0, *, n_samples: int = 5000,
                      dt: float = 0.01) -> tuple[ClosedLoopRecord, np.ndarray]:
    """The arm noise-free under the ramped end force (:func:`arm_ramp_force`), the same LQR gain.

    Parameters
    ----------
    seed : int
        Seed of the reference.
    n_samples : int
        Number of samples (5000 = 50 s: the ramp and 10 s on either side).
    dt : float
        Sample time, s.

    Returns
    -------
    record : ClosedLoopRecord
    A_cl : ndarray, shape (n_samples, 4, 4)
        The frozen closed-loop matrices per sample (read-only).
    """
    system = _arm_system(int(n_samples), float(dt), True)
    return _closed_loop_record(system, "two_link_arm_ramp", seed, None, n_samples, dt), system[2]


def two_link_arm_ensemble(n_experiments: int, seed: int = 0, *, snr: float | None = None,
                          n_samples: int = 10_000, dt: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    """An ensemble of zero-initial-state experiments on the arm, for TV-ERA.

    Parameters
    ----------
    n_experiments : int
        Number of experiments (independent white references).
    seed : int
        Seed of the references and noise.
    snr : float, optional
        Per-output SNR over the whole ensemble; None for noise-free.
    n_samples : int
        Samples per experiment.
    dt : float
        Sample time, s.

    Returns
    -------
    r, y : ndarray, shapes (n_experiments, N, 2) and (n_experiments, N, 4)
    """
    Ad, Bd, Acl, C, F, poles, ol = _arm_system(int(n_samples), float(dt))
    rng = np.random.default_rng(seed)
    r = rng.standard_normal((n_experiments, n_samples, 2))
    X = np.zeros((4, n_experiments))
    y = np.empty((n_experiments, n_samples, 4))
    for k in range(n_samples):
        y[:, k, :] = (C @ X).T
        X = Acl[k] @ X + Bd[k] @ r[:, k, :].T
    if snr is not None:
        y = y + rng.standard_normal(y.shape) * (y.std(axis=(0, 1)) / snr)
    return r, y


# --------------------------------------------------------------------------------------- spring-mass
def spring_mass_k1(t: np.ndarray) -> np.ndarray:
    """K1(t), N/m: 1000 / 500 / 1000 / 500 with jumps after t = 0.3, 0.8, 1.6 s."""
    t = np.asarray(t, dtype=float)
    return np.where(t <= 0.3, 1000.0, np.where(t <= 0.8, 500.0, np.where(t <= 1.6, 1000.0, 500.0)))


SPRING_MASS_JUMPS = (0.3, 0.8, 1.6)


def _spring_continuous(k1: float) -> tuple[np.ndarray, np.ndarray]:
    m1 = m2 = 1.0
    e1, e2, k2 = 1.0, 0.8, 2000.0
    Mi = np.diag([1 / m1, 1 / m2])
    K = np.array([[k1 + k2, -k2], [-k2, k2]])
    E = np.array([[e1 + e2, -e2], [-e2, e2]])
    Ac = np.block([[np.zeros((2, 2)), np.eye(2)], [-Mi @ K, -Mi @ E]])
    Bc = np.vstack([np.zeros((2, 2)), Mi])
    return Ac, Bc


def _output_feedback_lqr(A: np.ndarray, B: np.ndarray, C: np.ndarray, Q: np.ndarray,
                         R: np.ndarray) -> np.ndarray:
    """Static output feedback ``u = -F y`` minimising ``trace(P)`` of the discrete LQR cost."""
    r, m = B.shape[1], C.shape[0]

    def cost(fv: np.ndarray) -> float:
        F = fv.reshape(r, m)
        Acl = A - B @ F @ C
        if np.max(np.abs(np.linalg.eigvals(Acl))) >= 1.0:
            return 1e30
        P = solve_discrete_lyapunov(Acl.T, Q + C.T @ F.T @ R @ F @ C)
        return float(np.trace(P))

    res = minimize(cost, np.zeros(r * m), method="Nelder-Mead",
                   options={"xatol": 1e-8, "fatol": 1e-10, "maxiter": 4000})
    return res.x.reshape(r, m)


@lru_cache(maxsize=4)
def _spring_system(n_samples: int, dt: float):
    t = np.arange(n_samples) * dt
    k1 = spring_mass_k1(t)
    C = np.hstack([np.eye(2), np.zeros((2, 2))])
    disc = {v: _zoh(*_spring_continuous(v), dt) for v in np.unique(k1)}
    A0, B0 = disc[k1[0]]
    F = _output_feedback_lqr(A0, B0, C, np.eye(4), 1e-2 * np.eye(2))
    Ad = np.stack([disc[v][0] for v in k1])
    Bd = np.stack([disc[v][1] for v in k1])
    return _frozen_closed_loop(Ad, Bd, C, F)


def spring_mass(seed: int = 0, *, snr: float | None = None, n_samples: int = 10_000,
                dt: float = 0.0002) -> ClosedLoopRecord:
    """The 2-DOF spring-mass with stiffness jumps under LQR output feedback (paper's Fig. 1-2).

    Parameters
    ----------
    seed : int
        Seed of the reference forces and noise.
    snr : float, optional
        Per-output SNR; None for noise-free.
    n_samples : int
        Number of samples (10 000 = 2 s at dt = 0.0002 s).
    dt : float
        Sample time, s.

    Returns
    -------
    ClosedLoopRecord
    """
    system = _spring_system(int(n_samples), float(dt))
    return _closed_loop_record(system, "spring_mass", seed, snr, n_samples, dt)
