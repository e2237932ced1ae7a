"""Excitation signals: m-sequence structure (period, balance, windows, autocorrelation) and multisines."""

from __future__ import annotations

import numpy as np
import pytest

from sysid.signals import crest_factor, mls_bits, multisine, prbs


def _window_codes(s: np.ndarray, bits: int) -> np.ndarray:
    """Integer code of every circular ``bits``-long window of the 0/1 sequence ``s``."""
    ext = np.concatenate([s, s[: bits - 1]]).astype(np.int64)
    code = np.zeros(s.size, dtype=np.int64)
    for i in range(bits):
        code |= ext[i : i + s.size] << i
    return code


# 23 and 24 bits (8 and 17 M samples, ~11 s) are slow (`make test-slow`); 3..22 bits run in the suite
@pytest.mark.parametrize(
    "bits", [*range(3, 23), *(pytest.param(b, marks=pytest.mark.slow) for b in (23, 24))]
)
def test_mls_is_maximal_length(bits):
    s = mls_bits(bits)
    Np = 2**bits - 1
    assert s.size == Np
    assert set(np.unique(s)) == {0, 1}
    # balance: one more 1 than 0 per period
    assert int(s.sum()) == 2 ** (bits - 1)
    # every nonzero bits-long state appears exactly once per period (the defining property of an
    # m-sequence: the register visits all 2^bits - 1 nonzero states, so the period is maximal)
    codes = _window_codes(s, bits)
    counts = np.bincount(codes, minlength=2**bits)
    assert counts[0] == 0
    assert np.all(counts[1:] == 1)


@pytest.mark.parametrize("bits", [3, 4, 5, 7, 10, 13, 16])
def test_periodic_autocorrelation_is_two_valued(bits):
    a = 2.5
    u = prbs(bits, amplitude=a).u
    Np = u.size
    # circular autocorrelation at every lag through the FFT
    U = np.fft.rfft(u)
    r = np.fft.irfft(U * np.conj(U), n=Np) / Np
    np.testing.assert_allclose(r[0], a * a, rtol=1e-12)
    np.testing.assert_allclose(r[1:], -a * a / Np, atol=1e-9 * a * a)


def test_autocorrelation_24_bits_at_sample_lags():
    u = prbs(24).u
    Np = u.size
    rng = np.random.default_rng(0)
    for lag in [1, 2, 23, 24, 1000, *rng.integers(1, Np, 3)]:
        r = float(np.dot(u, np.roll(u, int(lag)))) / Np
        assert r == pytest.approx(-1.0 / Np, abs=1e-12)


def test_prbs_amplitude_offset_clock_periods():
    s = prbs(5, amplitude=0.3, clock=4, periods=3, offset=1.0)
    assert s.period_chips == 31
    assert s.period_samples == 124
    assert s.n_samples == 3 * 124
    assert set(np.round(np.unique(s.u), 12)) == {0.7, 1.3}
    one = s.u[:124]
    np.testing.assert_array_equal(s.u, np.tile(one, 3))
    # each chip held for 4 samples, chips follow the register sequence
    chips = one.reshape(31, 4)
    assert np.all(chips == chips[:, :1])
    np.testing.assert_array_equal(chips[:, 0] > 1.0, mls_bits(5).astype(bool))
    d = s.to_dict(include_samples=False)
    assert d["period_samples"] == 124 and "u" not in d
    np.testing.assert_allclose(s.time(dt=0.01)[-1], 0.01 * (3 * 124 - 1))


@pytest.mark.parametrize(
    ("kwargs", "err"),
    [
        ({"bits": 2}, ValueError),
        ({"bits": 25}, ValueError),
        ({"bits": 7, "clock": 0}, ValueError),
        ({"bits": 7, "periods": 0}, ValueError),
        ({"bits": 7, "amplitude": 0.0}, ValueError),
        ({"bits": 7.0}, ValueError),
        ({"bits": True}, ValueError),
        ({"bits": 7, "amplitude": True}, ValueError),
    ],
)
def test_prbs_rejects_bad_parameters(kwargs, err):
    with pytest.raises(err):
        prbs(**kwargs)


@pytest.mark.parametrize("K", [10, 50, 300])
def test_schroeder_multisine_crest_factor_is_low(K):
    m = multisine(2048, harmonics=range(1, K + 1), rms=0.5)
    assert m.crest_factor < 2.0
    assert crest_factor(m.u) == pytest.approx(m.crest_factor)
    np.testing.assert_allclose(np.sqrt(np.mean(m.u**2)), 0.5, rtol=1e-12)
    zero = multisine(2048, harmonics=range(1, K + 1), phase_rule="zero")
    np.testing.assert_allclose(zero.crest_factor, np.sqrt(2 * K), rtol=1e-9)
    rand = [
        multisine(2048, harmonics=range(1, K + 1), phase_rule="random", seed=s).crest_factor for s in range(5)
    ]
    assert m.crest_factor < np.median(rand)


def test_multisine_spectrum_flat_on_band_and_periodic():
    dt = 0.01
    m = multisine(1000, f_min_hz=2.0, f_max_hz=10.0, dt=dt, periods=2)
    # grid step 0.1 Hz: bins 20..100
    np.testing.assert_array_equal(m.harmonics, np.arange(20, 101))
    np.testing.assert_allclose(m.frequencies_hz, np.arange(20, 101) * 0.1)
    np.testing.assert_array_equal(m.u[:1000], m.u[1000:])
    X = np.abs(np.fft.rfft(m.u[:1000]))
    on = X[m.harmonics]
    np.testing.assert_allclose(on, on[0], rtol=1e-9)
    off = np.delete(X, m.harmonics)
    assert np.max(off) < 1e-9 * on[0]


def test_multisine_rejects_empty_band():
    with pytest.raises(ValueError, match="no grid frequency"):
        multisine(100, f_min_hz=0.201, f_max_hz=0.209, dt=1.0)
    with pytest.raises(ValueError):
        multisine(100, harmonics=[60])
