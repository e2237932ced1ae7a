"""Correlation sums, residual autocorrelation and the classical residual tests.

The order sweep needs a few lags (``<= 101``) of the auto- and cross-correlations of long records. Those are
computed here by blocked matrix products (``lagged_products``), which touch every sample once and run at
BLAS speed: about 8 N (B + K) flops for K lags and block length B ~ K, and no N x K regressor matrix. A
record that fits in cache (channels x samples <= 2^17) takes one small product per lag instead, which
costs less than the blocks' copies (a third of the time at N = 10^4).
"""

from __future__ import annotations

import functools
import math

import numpy as np
import scipy.fft
import scipy.linalg
import scipy.signal
import scipy.special

try:  # the Levinson-Durbin solver behind scipy.linalg.solve_toeplitz, without its argument handling
    from scipy.linalg._solve_toeplitz import levinson as _levinson
except ImportError:  # pragma: no cover - a scipy that moved it: the public function (the same numbers)
    _levinson = None

from sysid._validation import integer

__all__ = [
    "autocorrelation",
    "residual_tests",
    "residual_tests_inputs",
    "cross_correlation_test",
    "lagged_products",
    "ljung_box",
    "welch_spectra",
]

_CHUNK = 1 << 15  # samples per matrix product: keeps the blocks in cache
_FFT_MIN_LAG = 256  # above this many lags the FFT is cheaper (and the block products would be large)
_DIRECT_MAX_SAMPLES = 1 << 17  # channels x samples up to which each lag is one product (the record in cache)


@functools.lru_cache(maxsize=16)
def _hann(n: int) -> np.ndarray:
    """``scipy.signal.get_window("hann", n)``, computed once per segment length (read-only)."""
    w = scipy.signal.get_window("hann", n)
    w.flags.writeable = False
    return w


def _chi2_sf(x: float, df: int) -> float:
    """``scipy.stats.chi2.sf(x, df)`` (the same special function, without the distribution's overhead)."""
    return float(scipy.special.chdtrc(df, x)) if not x < 0 else 1.0  # NaN stays NaN


def _lagged_products_fft(X: np.ndarray, K: int) -> np.ndarray:
    """``lagged_products`` through zero-padded FFTs (for many lags)."""
    m, L = X.shape
    nfft = scipy.fft.next_fast_len(L + K + 1, real=True)
    F = scipy.fft.rfft(X, nfft, axis=1)
    out = np.empty((m, m, K + 1))
    for p in range(m):
        for q in range(p, m):
            c = scipy.fft.irfft(F[p] * np.conj(F[q]), nfft)
            out[p, q] = c[: K + 1]  # sum_s x_p(s) x_q(s - k)
            if q != p:
                out[q, p, 0] = c[0]
                out[q, p, 1:] = c[nfft - K :][::-1]  # negative lags of (p, q) = positive lags of (q, p)
    return out


def lagged_products(X: np.ndarray, max_lag: int) -> np.ndarray:
    """Full-range lagged product sums of a multichannel signal.

    Parameters
    ----------
    X : ndarray, shape (m, L)
        ``m`` channels of ``L`` samples.
    max_lag : int
        Largest lag ``K >= 0``.

    Returns
    -------
    ndarray, shape (m, m, K + 1)
        ``C[p, q, k] = sum_{s=k}^{L-1} X[p, s] X[q, s - k]`` (samples outside ``0..L-1`` count as zero).
        So ``C[:, :, k]`` is ``L`` times the biased correlation estimate ``R(k) = E[x(t) x(t-k)^T]``.

    Notes
    -----
    The record is cut into blocks of ``B`` samples; with ``P[b, i] = x(bB + i)`` and
    ``Q[b, j] = x(bB + j - K)`` (``j = 0..B+K-1``, a strided view copied chunk by chunk), the product
    ``G = P^T Q`` summed over blocks holds every lagged sum on its diagonals:
    ``C[k] = sum_i G[i, i + K - k]``.
    """
    X = np.atleast_2d(np.asarray(X, dtype=float))
    m, L = X.shape
    K = integer("max_lag", max_lag, minimum=0)
    if K > _FFT_MIN_LAG:
        return _lagged_products_fft(X, K)
    if m * L <= _DIRECT_MAX_SAMPLES:
        # a record that fits in cache: one (m x m) product per lag is cheaper than the blocks' copies
        out = np.empty((m, m, K + 1))
        for k in range(min(K, L - 1) + 1):
            out[:, :, k] = X[:, k:] @ X[:, : L - k].T
        out[:, :, L:] = 0.0  # lags beyond the record
        return out
    B = max(K, 16)
    nb = -(-L // B)
    Xp = np.zeros((m, K + nb * B))
    Xp[:, K : K + L] = X
    G = np.zeros((m * B, m * (B + K)))
    cb = max(1, _CHUNK // B)
    stride = Xp.strides[1]
    for b0 in range(0, nb, cb):
        b1 = min(nb, b0 + cb)
        n = b1 - b0
        P = np.empty((n, m * B))
        Q = np.empty((n, m * (B + K)))
        for c in range(m):
            P[:, c * B : (c + 1) * B] = Xp[c, K + b0 * B : K + b1 * B].reshape(n, B)
            Q[:, c * (B + K) : (c + 1) * (B + K)] = np.lib.stride_tricks.as_strided(
                Xp[c, b0 * B :], shape=(n, B + K), strides=(B * stride, stride), writeable=False
            )
        G += P.T @ Q
    out = np.empty((m, m, K + 1))
    for p in range(m):
        for q in range(m):
            g = G[p * B : (p + 1) * B, q * (B + K) : (q + 1) * (B + K)]
            for k in range(K + 1):
                out[p, q, k] = np.trace(g, offset=K - k)
    return out


def autocorrelation(e: np.ndarray, max_lag: int) -> np.ndarray:
    """Normalised (biased) autocorrelation ``rho(k) = r(k) / r(0)``, ``k = 0..max_lag``.

    Parameters
    ----------
    e : array_like
        Signal (its mean is removed first).
    max_lag : int
        Largest lag.

    Returns
    -------
    ndarray
        ``rho(0..max_lag)`` with ``rho(0) = 1`` (all zeros if the signal is identically zero).
    """
    e = np.asarray(e, dtype=float)
    e = e - e.mean()
    c = lagged_products(e[None, :], max_lag)[0, 0]
    return c / c[0] if c[0] > 0 else np.zeros_like(c)


def ljung_box(acf: np.ndarray, n: int, lags: int, *, model_df: int = 0, alpha: float = 0.01) -> dict:
    """Ljung-Box portmanteau test of whiteness from a normalised autocorrelation.

    Parameters
    ----------
    acf : ndarray
        ``rho(0..K)`` with ``K >= lags``.
    n : int
        Number of residuals the autocorrelation came from.
    lags : int
        Number of lags ``m`` in ``Q = n (n + 2) sum_{k=1}^{m} rho(k)^2 / (n - k)``.
    model_df : int
        Degrees of freedom subtracted from ``lags`` (0, as Ljung's ``resid`` test does).
    alpha : float
        Significance level; ``passed`` is ``p_value >= alpha``.

    Returns
    -------
    dict
        ``statistic``, ``p_value``, ``lags``, ``df``, ``alpha``, ``passed``.
    """
    k = np.arange(1, lags + 1)
    q = float(n * (n + 2) * np.sum(acf[1 : lags + 1] ** 2 / (n - k)))
    df = max(lags - model_df, 1)
    p = _chi2_sf(q, df)
    return {"statistic": q, "p_value": p, "lags": int(lags), "df": int(df), "alpha": float(alpha),
            "passed": bool(p >= alpha)}


def cross_correlation_test(
    e: np.ndarray, u: np.ndarray, lags: int, *, alpha: float = 0.01, products: np.ndarray | None = None
) -> tuple[dict, np.ndarray]:
    """Residual / input independence test on ``r_eu(tau)``, ``tau = 0..lags`` (past inputs).

    Parameters
    ----------
    e : array_like
        Residuals.
    u : array_like
        Input samples aligned with ``e`` (same length).
    lags : int
        Largest lag.
    alpha : float
        Significance level; ``passed`` is ``p_value >= alpha``.
    products : ndarray, optional
        ``lagged_products([e - mean, u - mean], >= lags)`` if already computed.

    Returns
    -------
    dict
        ``statistic``, ``p_value``, ``lags``, ``df``, ``alpha``, ``passed``, ``max_abs_correlation``.
    ndarray
        The normalised cross-correlation ``rho_eu(tau) = r_eu(tau) / sqrt(r_e(0) r_u(0))``, ``tau = 0..lags``.

    Notes
    -----
    Ljung (1999, eq. 16.67): with white residuals independent of the input,
    ``N rho^T C_u^{-1} rho`` is asymptotically chi-square with ``lags + 1`` degrees of freedom, where
    ``C_u`` is the Toeplitz matrix of the input's normalised autocorrelation (which makes the test valid
    for coloured inputs too).
    """
    n = np.size(e)
    if products is None:
        e = np.asarray(e, dtype=float)
        u = np.asarray(u, dtype=float)
        products = lagged_products(np.vstack([e - e.mean(), u - u.mean()]), lags)
    c = products[:, :, : lags + 1]
    return _cross_test(n, c[0, 0], c[1, 1], c[0, 1], lags, alpha)


def _cross_test(n: int, ree: np.ndarray, ruu: np.ndarray, reu: np.ndarray, lags: int,
                alpha: float) -> tuple[dict, np.ndarray]:
    """:func:`cross_correlation_test` from the lagged sums ``ree``, ``ruu``, ``reu`` (lags ``0..lags``)."""
    if ree[0] <= 0 or ruu[0] <= 0:
        rho = np.zeros(lags + 1)
        return ({"statistic": 0.0, "p_value": 1.0, "lags": int(lags), "df": int(lags + 1),
                 "alpha": float(alpha), "passed": True, "max_abs_correlation": 0.0}, rho)
    rho = reu / np.sqrt(ree[0] * ruu[0])
    rho_u = ruu / ruu[0]
    try:
        # |rho|, |rho_u| <= 1: a finite sum means finite values (what the finiteness check would refuse)
        if not math.isfinite(float(np.add.reduce(rho)) + float(np.add.reduce(rho_u))):
            raise ValueError("non-finite correlations")
        w = _solve_symmetric_toeplitz(rho_u, rho)
        stat = float(n * rho @ w)
    except (np.linalg.LinAlgError, ValueError):
        stat = float(n * rho @ np.linalg.lstsq(scipy.linalg.toeplitz(rho_u), rho, rcond=None)[0])
    df = lags + 1
    p = _chi2_sf(stat, df)
    return ({"statistic": stat, "p_value": p, "lags": int(lags), "df": int(df), "alpha": float(alpha),
             "passed": bool(p >= alpha), "max_abs_correlation": float(np.max(np.abs(rho)))}, rho)


def _solve_symmetric_toeplitz(c: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``scipy.linalg.solve_toeplitz(c, b, check_finite=False)`` for a real 1-D ``c`` and ``b``: its
    Levinson-Durbin call on the same values (``r = conj(c)``, so ``[r[K:0:-1], c]``), without the
    function's array-API and batch wrappers (~25 us of a ~35 us call at 26 lags). Raises
    ``np.linalg.LinAlgError`` for a singular leading minor, as the function does."""
    if _levinson is None:
        return scipy.linalg.solve_toeplitz(c, b, check_finite=False)
    x, _ = _levinson(np.concatenate((c[:0:-1], c)), np.ascontiguousarray(b))
    return x


def _zero_padded(b: np.ndarray, K: int) -> np.ndarray:
    """``b`` behind ``K`` zeros: the first operand of :func:`lagged_dot`'s ``np.correlate``."""
    return np.concatenate((np.zeros(K), b))


def _lagged_dot_padded(a: np.ndarray, b_padded: np.ndarray, K: int) -> np.ndarray:
    """:func:`lagged_dot` of ``a`` with ``b`` given as ``_zero_padded(b, K)`` (one padding for several
    sums with the same ``b``)."""
    if a.size == 0:
        return np.zeros(K + 1)
    return np.correlate(b_padded, a, "valid")[::-1]


def lagged_dot(a: np.ndarray, b: np.ndarray, K: int) -> np.ndarray:
    """``sum_{s=k}^{L-1} a(s) b(s - k)`` for ``k = 0..K`` (zero beyond the record), one dot product per lag.

    For a record in cache and a few lags this is the cheapest form, and a test needs only the sums it reads
    (``lagged_products`` forms every pair). With ``b`` behind ``K`` zeros, lag ``k`` is the dot product of
    ``a`` with the window starting at ``K - k``: ``np.correlate``'s "valid" outputs, all lags in one call.
    """
    if a.size == 0:
        return np.zeros(K + 1)
    return _lagged_dot_padded(a, _zero_padded(b, K), K)


def residual_tests(e: np.ndarray, u: np.ndarray, lags: int, *, alpha: float = 0.01) -> dict:
    """Residual autocorrelation, Ljung-Box whiteness and residual/input test from one correlation pass.

    Parameters
    ----------
    e : array_like
        Residuals.
    u : array_like
        Input aligned with ``e``.
    lags : int
        Largest lag of both tests.
    alpha : float
        Significance level.

    Returns
    -------
    dict
        ``acf`` (``rho_e(0..lags)``), ``whiteness`` (see :func:`ljung_box`), ``cross_correlation`` and ``ccf``
        (see :func:`cross_correlation_test`).
    """
    return residual_tests_inputs(e, u, lags, alpha=alpha)


def residual_tests_inputs(e: np.ndarray, U: np.ndarray, lags: int, *, alpha: float = 0.01) -> dict:
    """:func:`residual_tests` against each of several inputs: the whiteness test once, and the residual/input
    test of the input with the smallest p-value.

    Parameters
    ----------
    e : array_like
        Residuals, length ``n``.
    U : array_like, shape (n_inputs, n)
        Inputs aligned with ``e``.
    lags : int
        Largest lag of both tests.
    alpha : float
        Significance level.

    Returns
    -------
    dict
        As :func:`residual_tests`; with several inputs ``cross_correlation`` also has ``input`` (the index of
        that input) and ``passed`` is true only if every input's test passed.
    """
    e = np.asarray(e, dtype=float)
    U = np.atleast_2d(np.asarray(U, dtype=float))
    n = e.size
    ec = e - e.mean()
    # the residual's own sums once; per input its autocorrelation and the residual/input sums
    direct = 2 * n <= _DIRECT_MAX_SAMPLES and lags <= _FFT_MIN_LAG
    ree = _lagged_dot_padded(ec, _zero_padded(ec, lags), lags) if direct else None
    ccs, ccfs = [], []
    for u in U:
        uc = u - u.mean()
        if direct:
            uc_padded = _zero_padded(uc, lags)  # shared by r_uu and r_eu
            ruu, reu = _lagged_dot_padded(uc, uc_padded, lags), _lagged_dot_padded(ec, uc_padded, lags)
        else:
            c = lagged_products(np.vstack([ec, uc]), lags)
            ree = c[0, 0] if ree is None else ree
            ruu, reu = c[1, 1], c[0, 1]
        cc, ccf = _cross_test(n, ree, ruu, reu, lags, alpha)
        ccs.append(cc)
        ccfs.append(ccf)
    acf = ree / ree[0] if ree[0] > 0 else np.zeros_like(ree)
    worst = int(np.argmin([cc["p_value"] for cc in ccs]))
    cc = dict(ccs[worst])
    if U.shape[0] > 1:
        cc["input"] = worst
        cc["passed"] = all(c["passed"] for c in ccs)
    return {"acf": acf, "whiteness": ljung_box(acf, n, lags, alpha=alpha), "cross_correlation": cc,
            "ccf": ccfs[worst]}


def welch_spectra(u: np.ndarray, y: np.ndarray, nperseg: int, dt: float) -> tuple[np.ndarray, ...]:
    """Welch auto- and cross-spectra of two records (Hann window, 50 % overlap, mean removed per segment).

    The same estimate as ``scipy.signal.welch`` / ``scipy.signal.csd`` (density scaling, one-sided), with the
    segment FFTs of ``u`` and ``y`` computed once and shared by the three spectra.

    Parameters
    ----------
    u, y : array_like
        Records of equal length ``>= nperseg``.
    nperseg : int
        Segment length.
    dt : float
        Sample time in seconds.

    Returns
    -------
    f : ndarray
        Frequencies ``0 .. 1/(2 dt)`` in Hz (``nperseg // 2 + 1`` points).
    Puu, Pyy : ndarray
        Auto-spectral densities.
    Puy : ndarray of complex
        Cross-spectral density ``E[conj(U) Y]`` (so ``H1 = Puy / Puu``).
    """
    u = np.ascontiguousarray(u, dtype=float)  # contiguous: the segments below are views of its buffer
    y = np.ascontiguousarray(y, dtype=float)
    step = nperseg // 2
    nseg = 1 + (u.size - nperseg) // step
    win = _hann(nperseg)  # periodic Hann, scipy's default
    scale = 1.0 / (np.sum(win**2) / dt)  # density scaling, as scipy.signal.welch
    f = np.fft.rfftfreq(nperseg, dt)
    Puu = np.zeros(f.size)
    Pyy = np.zeros(f.size)
    Puy = np.zeros(f.size, complex)
    per = max(1, (1 << 18) // nperseg)  # segments per batch
    for s0 in range(0, nseg, per):
        s1 = min(nseg, s0 + per)
        idx = s0 * step
        # both records' segments, mean removed and windowed, in one array: one FFT call, one |.|^2 pass
        seg = np.empty((2, s1 - s0, nperseg))
        for x, out in ((u, seg[0]), (y, seg[1])):
            # the overlapping segments as a view (np.ndarray on the record's buffer: as_strided's wrapping
            # costs ~7 us a call)
            sx = np.ndarray((s1 - s0, nperseg), dtype=float, buffer=x, offset=idx * 8, strides=(step * 8, 8))
            np.subtract(sx, np.add.reduce(sx, axis=1, keepdims=True) / nperseg, out=out)  # ndarray.mean's ops
        seg *= win
        F = np.fft.rfft(seg, axis=2)
        power = F.real**2
        power += F.imag**2
        auto = np.sum(power, axis=1)
        Puu += auto[0]
        Pyy += auto[1]
        Puy += np.sum(F[0].conj() * F[1], axis=0)
    norm = scale / nseg
    Puu *= norm
    Pyy *= norm
    Puy *= norm
    # one-sided: double all but DC (and Nyquist for even nperseg)
    last = -1 if nperseg % 2 == 0 else None
    Puu[1:last] *= 2
    Pyy[1:last] *= 2
    Puy[1:last] *= 2
    return f, Puu, Pyy, Puy
